"""Known-pose matching: the fundamental matrix of two recorded poses, matches the poses
allow (epipolar band, in front of both cameras), pairing by view overlap, and rebuilds with
either SIFT extractor."""

from __future__ import annotations

import re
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


def face_pictures(cfg_name: str = "tiny") -> tuple[list[ImageInput], Intrinsics]:
    cfg = preset(cfg_name)
    cache = ViewCache(cfg)
    images = []
    for r in range(cfg.grid.rows):
        for c in range(cfg.grid.cols):
            img, pose = cache.get("+x", (r, c))
            images.append(ImageInput(f"{r}{c}.png", rgb=np.array(img), pose=pose, face="+x", depth_m=2.8))
    cam = cfg.camera
    return images, Intrinsics(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)


@pytest.mark.parametrize("extractor", ["opencv", "colmap"])
def test_both_extractors_rebuild_a_face_with_known_poses(extractor: str, tmp_path: Path) -> None:
    images, k = face_pictures()
    res = reconstruct(images, k, tmp_path / "m", ReconOptions(extractor=extractor, dense="off"))  # type: ignore[arg-type]
    assert res.poses == "known" and res.pairs == "overlap"
    assert res.registered == len(images) and res.points > 100
    assert res.mean_reprojection_error_px < 1.0


def reference_guided(
    xa: np.ndarray,
    da: np.ndarray,
    xb: np.ndarray,
    db: np.ndarray,
    a: Pose,
    b: Pose,
    band: float,
    k: np.ndarray = K,
) -> np.ndarray:
    """guided_matches by its definition, on every pair (numpy, O(Na * Nb))."""
    ia, jb = np.meshgrid(np.arange(len(xa)), np.arange(len(xb)), indexing="ij")
    cand = np.c_[ia.ravel(), jb.ravel()]
    allowed = np.zeros((len(xa), len(xb)), bool)
    ok = guided.allowed_matches(cand, xa, xb, a, b, k, band)
    allowed[ok[:, 0], ok[:, 1]] = True
    dots = np.where(allowed, da.astype(np.int64) @ db.astype(np.int64).T, 0)

    def one_way(d: np.ndarray) -> np.ndarray:
        best = np.full(len(d), -1)
        for i, row in enumerate(d):
            order = np.argsort(-row, kind="stable")
            d1, d2 = row[order[0]], (row[order[1]] if len(row) > 1 else 0)
            if d1 <= 0:
                continue
            a1 = np.arccos(min(d1 / 512.0**2, 1.0))
            a2 = np.arccos(min(d2 / 512.0**2, 1.0))
            if a1 <= guided.MAX_DISTANCE and a1 < guided.MAX_RATIO * a2:
                best[i] = order[0]
        return best

    ab, ba = one_way(dots), one_way(dots.T)
    return np.array([(i, j) for i, j in enumerate(ab) if j >= 0 and ba[j] == i], dtype=np.int64).reshape(
        -1, 2
    )


def sift_like(rng: np.random.Generator, n: int) -> np.ndarray:
    """uint8 descriptors of norm about 512, as COLMAP stores SIFT (L1-root)."""
    d = rng.gamma(0.6, size=(n, 128))
    d = np.sqrt(d / d.sum(1, keepdims=True)) * 512
    return np.minimum(np.round(d), 255).astype(np.uint8)


def sideways_views(tilt_deg: float) -> tuple[Pose, Pose, np.ndarray]:
    """Two cameras side by side looking the same way (the drones' grid): epipolar lines
    horizontal (``tilt_deg`` 0) or nearly so."""
    r = look_rotation([0.0, 1.0, 0.0])
    t = np.radians(tilt_deg)
    roll = np.array([[np.cos(t), -np.sin(t), 0.0], [np.sin(t), np.cos(t), 0.0], [0.0, 0.0, 1.0]])
    a = Pose(r, np.array([0.0, -3.0, 0.5]))
    b = Pose(r @ roll, np.array([0.5, -3.0, 0.5]))
    rng = np.random.default_rng(1)
    return a, b, rng.uniform([-1, -0.5, -0.2], [1.5, 0.5, 1.2], size=(200, 3))


VIEWS = {
    "general": two_views,
    "sideways": lambda: sideways_views(0.0),
    "rolled": lambda: sideways_views(1e-7),
    "barely rolled": lambda: sideways_views(1e-18),
}


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("views", sorted(VIEWS))
def test_guided_matching_equals_its_brute_force_definition(views: str, seed: int) -> None:
    """True correspondences (noisy descriptors), clutter, near-duplicates and points just
    inside and outside the band, for lines of any slope, exactly horizontal and nearly so:
    the kernel gives exactly what every pair gives."""
    rng = np.random.default_rng(seed)
    a, b, pts = VIEWS[views]()
    xa, xb = project(a, pts), project(b, pts)
    desc = sift_like(rng, len(pts))
    noise = rng.integers(-12, 13, size=desc.shape)
    da = desc
    db = np.clip(desc.astype(int) + noise, 0, 255).astype(np.uint8)
    f = guided.fundamental(a, b, K)
    line = np.c_[xa, np.ones(len(xa))] @ f.T
    normal = line[:, :2] / np.hypot(line[:, 0], line[:, 1])[:, None]
    band = 2.0
    xb = xb + normal * rng.uniform(-2.5, 2.5, size=(len(xb), 1))  # some inside the band, some out
    clutter_a = rng.uniform([0, 0], SIZE, size=(150, 2))
    clutter_b = rng.uniform([0, 0], SIZE, size=(170, 2))
    dup = rng.integers(0, len(pts), 40)  # near-duplicate descriptors: ambiguous for the ratio test
    xa = np.concatenate([xa, clutter_a])
    xb = np.concatenate([xb, clutter_b, xb[dup] + rng.normal(0, 0.5, (40, 2))])
    da = np.concatenate([da, sift_like(rng, 150)])
    db = np.concatenate([db, sift_like(rng, 170), db[dup]])
    got = guided.guided_matches(xa, da, xb, db, a, b, K, band)
    want = reference_guided(xa, da, xb, db, a, b, band)
    np.testing.assert_array_equal(got, want)
    assert 20 < len(got) < len(pts)  # the case exercises both outcomes
    # the reverse direction is the same matching, mirrored
    back = guided.guided_matches(xb, db, xa, da, b, a, K, band)
    np.testing.assert_array_equal(back[np.lexsort((back[:, 0], back[:, 1]))][:, ::-1], got)


def test_guided_matching_of_nothing_and_of_lone_candidates() -> None:
    a, b, pts = two_views()
    empty = np.zeros((0, 2))
    none = np.zeros((0, 128), np.uint8)
    d = sift_like(np.random.default_rng(1), 1)
    assert guided.guided_matches(empty, none, project(b, pts[:1]), d, a, b, K, 2.0).shape == (0, 2)
    lone = guided.guided_matches(project(a, pts[:1]), d, project(b, pts[:1]), d, a, b, K, 2.0)
    np.testing.assert_array_equal(lone, [[0, 0]])  # identical descriptors, no rival: kept
    far = guided.guided_matches(project(a, pts[:1]), d, project(b, pts[1:2]), d, a, b, K, 2.0)
    assert far.shape == (0, 2)  # the same descriptor, off the epipolar line: not allowed


def test_guided_matching_of_real_sift_equals_its_definition() -> None:
    """Rendered pictures' SIFT (repeated texture, many near-equal descriptors) in COLMAP's
    uint8 form and convention, between grid neighbours and across the grid."""
    from dmarl.features import cv

    images, intr = face_pictures()
    k = intrinsics_matrix(intr.fx, intr.fy, intr.cx, intr.cy)
    feats = []
    for im in images[:4]:
        kps, desc = cv.extract_sift(im.rgb, 600, 0.03)  # type: ignore[arg-type]
        d = desc / np.maximum(desc.sum(axis=1, keepdims=True), 1e-12)
        feats.append(
            (
                kps[:, :2].astype(np.float64) + 0.5,
                np.minimum(np.round(np.sqrt(d) * 512), 255).astype(np.uint8),
            )
        )
    for i, j in ((0, 1), (0, 3), (2, 1)):
        (xa, da), (xb, db) = feats[i], feats[j]
        a, b = images[i].pose, images[j].pose
        assert a is not None and b is not None
        got = guided.guided_matches(xa, da, xb, db, a, b, k, 4.0)
        np.testing.assert_array_equal(got, reference_guided(xa, da, xb, db, a, b, 4.0, k))
        assert len(got) > 50


def test_guided_and_colmap_matchers_rebuild_the_same_face(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    images, intr = face_pictures()
    results = {}
    for name, opts in (
        ("guided", ReconOptions(dense="off")),
        ("colmap", ReconOptions(matcher="colmap", dense="off")),
    ):
        results[name] = reconstruct(images, intr, tmp_path / name, opts)
    for res in results.values():
        assert res.registered == len(images) and res.points > 100 and res.mean_reprojection_error_px < 1.0
    g, c = results["guided"], results["colmap"]
    assert abs(g.points - c.points) < 0.15 * c.points  # different matchers, about the same model
    # without numba the guided matcher is COLMAP's: the same model as matcher = "colmap"
    monkeypatch.setattr(guided, "guided_available", lambda: False)
    fallback = reconstruct(images, intr, tmp_path / "fallback", ReconOptions(dense="off", num_threads=1))
    one = reconstruct(
        images, intr, tmp_path / "one", ReconOptions(matcher="colmap", dense="off", num_threads=1)
    )
    assert fallback.points == one.points and fallback.verified_pairs == one.verified_pairs


def test_guided_matching_refuses_bad_arrays_and_non_finite_geometry() -> None:
    a, b, pts = two_views()
    xa, xb = project(a, pts), project(b, pts)
    d = sift_like(np.random.default_rng(2), len(pts))
    nan_pose = Pose(b.rotation, np.array([np.nan, 0.0, 0.0]))
    bad_points = xa.copy()
    bad_points[0, 0] = np.inf
    cases = [
        ((np.c_[xa, xa], d, xb, d, a, b, K, 2.0), "shape (N, 2)"),  # COLMAP's (N, 4) keypoints
        ((xa, d.astype(np.float32), xb, d, a, b, K, 2.0), "uint8"),
        ((xa, d[:-1], xb, d, a, b, K, 2.0), "uint8 descriptors of shape"),
        ((bad_points, d, xb, d, a, b, K, 2.0), "finite"),
        ((xa, d, xb, d, a, nan_pose, K, 2.0), "not finite"),
        ((xa, d, xb, d, a, b, K, float("nan")), "bad epipolar band"),
    ]
    for args, words in cases:
        with pytest.raises(ValueError, match=re.escape(words)):
            guided.guided_matches(*args)


def test_a_picture_without_features_and_a_damaged_pose(tmp_path: Path) -> None:
    """A flat picture among textured ones is left out with a note (both matchers); a pose
    that is not finite is one clear error."""
    images, intr = face_pictures()
    flat = ImageInput(
        "flat.png", rgb=np.full_like(images[0].rgb, 128), pose=images[0].pose, face="+x", depth_m=2.8
    )  # type: ignore[arg-type]
    for matcher in ("guided", "colmap"):
        res = reconstruct(
            [*images, flat], intr, tmp_path / matcher, ReconOptions(matcher=matcher, dense="off")
        )  # type: ignore[arg-type]
        assert res.registered == len(images) and any("fewer than" in n for n in res.notes)
    broken = ImageInput(
        "nan.png", rgb=images[1].rgb, pose=Pose(np.eye(3), np.array([np.nan, 0, 0])), face="+x"
    )
    with pytest.raises(ReconstructionError, match="not finite"):
        reconstruct([*images, broken], intr, tmp_path / "nan", ReconOptions(dense="off"))


def test_the_warm_up_loads_the_kernel_a_rebuild_then_calls() -> None:
    """In a new process, the warm-up thread loads the matcher's kernel for the very types a
    rebuild passes (float32 keypoints as COLMAP stores them, uint8 SIFT): the first real
    match then loads nothing more."""
    import subprocess
    import sys

    code = (
        "import numpy as np\n"
        "from dmarl.core.geometry import Pose\n"
        "from dmarl.recon import guided\n"
        "guided.warm_up().join(120)\n"
        "k = guided._KERNEL[0]\n"
        "before = list(k.signatures)\n"
        "rng = np.random.default_rng(0)\n"
        "x = rng.uniform(0, 600, (300, 2)).astype(np.float32)\n"
        "d = rng.integers(0, 120, (300, 128), dtype=np.uint8)\n"
        "a = Pose(np.eye(3), np.zeros(3))\n"
        "b = Pose(np.eye(3), np.array([0.3, 0.0, 0.0]))\n"
        "kk = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])\n"
        "guided.guided_matches(x, d, x + np.float32(1), d, a, b, kk, 2.0)\n"
        "print(len(before), list(k.signatures) == before)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True
    )
    assert out.stdout.split() == ["1", "True"], out.stdout + out.stderr


def test_a_failing_warm_up_is_silent(monkeypatch: pytest.MonkeyPatch) -> None:
    import threading

    raised: list[object] = []
    monkeypatch.setattr(threading, "excepthook", raised.append)

    def broken(*a: object, **k: object) -> None:
        raise RuntimeError("no kernel")

    monkeypatch.setattr(guided, "guided_matches", broken)
    guided.warm_up().join(60)
    assert raised == []
