"""Tests of dmarl.world: textures, scene geometry, viewpoints, renderer and view cache."""

from __future__ import annotations

import dataclasses
import itertools
from pathlib import Path

import numpy as np
import pytest

from dmarl.config import FACES, BoxSpec, CameraConfig, GridConfig, MissionConfig, SceneConfig, preset
from dmarl.core.geometry import Pose
from dmarl.errors import ConfigError
from dmarl.world import (
    Renderer,
    Scene,
    ViewCache,
    all_viewpoints,
    available_photos,
    build_scene,
    build_textures,
    corner_transition_poses,
    jittered_pose,
    project_points,
    viewpoint_pose,
)
from dmarl.world.textures import MIN_GROUND_TILES, Texture, _pieces, box_face_extent_m, load_photo
from dmarl.world.viewpoints import look_rotation

# A scene whose exposed surface is known by hand: a 2 x 2 x 1 box with a 1 x 1 x 1 box on top.
STACK = SceneConfig(
    name="stack",
    boxes=(
        BoxSpec(center=(0.0, 0.0, 0.5), size=(2.0, 2.0, 1.0)),
        BoxSpec(center=(0.0, 0.0, 1.5), size=(1.0, 1.0, 1.0)),
    ),
    ground_size_m=8.0,
    texture_px_per_m=60.0,
)


@pytest.fixture(scope="module")
def tiny_cfg() -> MissionConfig:
    return preset("tiny")


@pytest.fixture(scope="module")
def tiny_scene(tiny_cfg: MissionConfig) -> Scene:
    return build_scene(tiny_cfg)


@pytest.fixture(scope="module")
def tiny_renderer(tiny_cfg: MissionConfig, tiny_scene: Scene) -> Renderer:
    return Renderer(tiny_scene, tiny_cfg.camera)


@pytest.fixture(scope="module")
def stack_cfg(tiny_cfg: MissionConfig) -> MissionConfig:
    return tiny_cfg.replace(scene=STACK)


@pytest.fixture(scope="module")
def stack_scene(stack_cfg: MissionConfig) -> Scene:
    return build_scene(stack_cfg)


# ----------------------------------------------------------------------------- textures


def test_photos_come_from_the_installed_scikit_image_folder() -> None:
    import skimage.data

    folder = Path(skimage.data.__file__).parent
    photos = available_photos()
    assert {"astronaut", "coffee", "chelsea", "rocket"} <= {p.name for p in photos}
    for p in photos:
        assert all((folder / f).is_file() for f in p.files)
        img = load_photo(p.name)
        assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
        assert not img.flags.writeable
        # the photo scikit-image's own loader gives (read from the file without it)
        loaded = getattr(skimage.data, p.loader)()
        want = np.asarray(loaded[0] if isinstance(loaded, tuple) else loaded)
        want = np.repeat(want[:, :, None], 3, axis=2) if want.ndim == 2 else want[:, :, :3]
        assert np.array_equal(img, want), p.name


def test_pieces_of_a_photo_are_disjoint_and_cover_it() -> None:
    pieces = _pieces(available_photos())
    for name, group in itertools.groupby(sorted(pieces, key=lambda p: p.photo), key=lambda p: p.photo):
        h, w = load_photo(name).shape[:2]
        cover = np.zeros((h, w), dtype=np.int64)
        for p in group:
            cover[p.rows[0] : p.rows[1], p.cols[0] : p.cols[1]] += 1
        assert (cover == 1).all(), name


def test_face_textures_match_face_sizes(tiny_cfg: MissionConfig) -> None:
    tex = build_textures(tiny_cfg.scene, tiny_cfg.seed)
    px = tiny_cfg.scene.texture_px_per_m
    for (i, face), t in tex.faces.items():
        w, h = box_face_extent_m(tiny_cfg.scene.boxes[i].size, face)
        assert t.image.shape == (round(h * px), round(w * px), 3)
        assert not t.image.flags.writeable
    # bottoms resting on the ground or on another box get no texture; tops always do
    assert (0, "-z") not in tex.faces and (1, "-z") not in tex.faces
    assert all((i, "+z") in tex.faces for i in range(len(tiny_cfg.scene.boxes)))


def test_textures_are_a_function_of_config_and_seed(tiny_cfg: MissionConfig) -> None:
    a = build_textures(tiny_cfg.scene, 3)
    build_textures.cache_clear()
    b = build_textures(tiny_cfg.scene, 3)
    assert a is not b
    assert np.array_equal(a.ground.image, b.ground.image)
    assert all(np.array_equal(a.faces[k].image, b.faces[k].image) for k in a.faces)
    c = build_textures(tiny_cfg.scene, 4)
    assert not np.array_equal(a.ground.image, c.ground.image)
    assert any(not np.array_equal(a.faces[k].image, c.faces[k].image) for k in a.faces)


def test_a_plain_ground_changes_no_box_texture(tiny_cfg: MissionConfig) -> None:
    """A plain ground skips the photo mosaic (the last of the scene's random draws: about a
    second at 2048 px): the boxes' textures are those of the same scene on a photo ground,
    and the ground is the plain concrete at the mosaic's size."""
    plain_scene = dataclasses.replace(tiny_cfg.scene, ground_texture="plain")
    photo, plain = build_textures(tiny_cfg.scene, 5), build_textures(plain_scene, 5)
    assert photo.faces.keys() == plain.faces.keys()
    assert all(np.array_equal(photo.faces[k].image, plain.faces[k].image) for k in photo.faces)
    assert photo.ground.origin.startswith("mosaic of ") and not plain.ground.origin.startswith("mosaic")
    assert plain.ground.image.shape == photo.ground.image.shape
    assert not np.array_equal(plain.ground.image, photo.ground.image)


def _windows(img: np.ndarray, k: int = 8) -> np.ndarray:
    """Every k x k window (all offsets) of the textured parts of an image, as rows of bytes."""
    win = np.lib.stride_tricks.sliding_window_view(img, (k, k, 3))[:, :, 0]
    textured = win.std(axis=(2, 3)).max(axis=2) > 4.0  # spatial contrast in some channel
    return np.asarray(win[textured].reshape(int(textured.sum()), -1))


def test_no_texture_window_occurs_twice(tiny_cfg: MissionConfig) -> None:
    tex = build_textures(tiny_cfg.scene, tiny_cfg.seed)
    wins = np.concatenate([_windows(t.image) for t in [*tex.faces.values(), tex.ground]])
    assert len(wins) > 100_000
    # two identical windows anywhere (same texture or not) would be a repeat
    proj = wins.astype(np.float64) @ np.random.default_rng(0).standard_normal((wins.shape[1], 4))
    _, first, counts = np.unique(np.round(proj, 6), axis=0, return_index=True, return_counts=True)
    assert counts.max() == 1, wins[first[counts > 1][0]]


def test_faces_get_different_photos(tiny_cfg: MissionConfig) -> None:
    tex = build_textures(tiny_cfg.scene, tiny_cfg.seed)
    origins = [t.origin.split(",")[0] for t in tex.faces.values()]
    assert len(set(origins)) == len(origins)
    assert tex.ground.origin.startswith("mosaic of ")
    assert tex.ground.origin.count(";") + 1 >= MIN_GROUND_TILES


def test_featureless_textures_are_flat(tiny_cfg: MissionConfig) -> None:
    sc = dataclasses.replace(tiny_cfg.scene, featureless=True)
    tex = build_textures(sc, 0)
    for t in [*tex.faces.values(), tex.ground]:
        assert (t.image == t.image.flat[0]).all()


# ----------------------------------------------------------------------------- scene


def test_face_frames_of_the_paper_boxes() -> None:
    cfg = preset("paper-boxes")
    scene = build_scene(cfg)
    fr = scene.face_frame("+x")
    np.testing.assert_allclose(fr.center, [0.8, 0.0, 0.7])
    np.testing.assert_allclose(fr.normal, [1, 0, 0])
    np.testing.assert_allclose(fr.right, [0, 1, 0])
    assert (fr.width_m, fr.height_m) == pytest.approx((1.2, 1.4))
    assert scene.face_frame("+y").width_m == pytest.approx(1.6)
    for face in FACES:
        f = scene.face_frame(face)
        # right = cross(forward, up) for a viewer looking at the face (forward = -normal)
        np.testing.assert_allclose(f.right, np.cross(-f.normal, f.up))
        np.testing.assert_allclose(f.up, [0, 0, 1])
    with pytest.raises(ConfigError, match="unknown face"):
        scene.face_frame("+z")


def test_exposed_surface_of_a_stack(stack_scene: Scene) -> None:
    pts, labels = stack_scene.sample_surface(0.05)
    area = {lab: int((labels == lab).sum()) * 0.05**2 for lab in set(labels.tolist())}
    # big box: 4 sides 2 x 1, top 4 - 1 hidden; small box: 4 sides 1 x 1, top 1; bottoms hidden
    assert area == pytest.approx({"+x": 3.0, "-x": 3.0, "+y": 3.0, "-y": 3.0, "top": 4.0})
    assert np.abs(stack_scene.distance_to_surface(pts)).max() < 1e-12
    # nothing sampled inside a box or under the small box
    assert not (np.abs(pts[:, :2]).max(axis=1) < 0.5 - 1e-9)[np.abs(pts[:, 2] - 1.0) < 1e-9].any()
    g_pts, g_labels = stack_scene.sample_surface(0.1, include_ground=True)
    ground = g_pts[g_labels == "ground"]
    assert len(ground) * 0.1**2 == pytest.approx(8.0**2 - 4.0)
    assert (np.abs(ground[:, :2]).max(axis=1) >= 1.0).all()
    with pytest.raises(ConfigError, match="spacing_m"):
        stack_scene.sample_surface(0.0)


def _box_distance(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.asarray(np.linalg.norm(np.maximum(np.maximum(lo - p, p - hi), 0), axis=1))


def test_distance_to_surface_matches_brute_force(tiny_scene: Scene) -> None:
    rng = np.random.default_rng(1)
    pts = rng.uniform([-1.5, -1.5, 0.0], [1.5, 1.5, 2.0], size=(400, 3))
    exact = tiny_scene.distance_to_surface(pts)
    spacing = 0.01
    surf, _ = tiny_scene.sample_surface(spacing)
    brute = np.array([np.sqrt(((surf - p) ** 2).sum(axis=1)).min() for p in pts])
    assert (exact <= brute + 1e-12).all()
    assert (brute - exact).max() <= spacing / np.sqrt(2) + 1e-9
    # outside every box the distance to the surface is the distance to the union of boxes
    outside = ~tiny_scene.inside(pts)
    by_box = np.min(
        [_box_distance(pts, lo, hi) for lo, hi in zip(tiny_scene.box_lo, tiny_scene.box_hi, strict=True)],
        axis=0,
    )
    np.testing.assert_allclose(exact[outside], by_box[outside], atol=1e-12)


def test_distance_ignores_hidden_faces(stack_scene: Scene) -> None:
    # inside the big box right under the small one: the big box's top is hidden there
    d = stack_scene.distance_to_surface([[0.0, 0.0, 0.95]])
    assert d[0] == pytest.approx(np.hypot(0.5, 0.05))
    on_ground = stack_scene.distance_to_surface([[3.0, 3.0, 0.2]], include_ground=True)
    assert on_ground[0] == pytest.approx(0.2)


# ----------------------------------------------------------------------------- viewpoints


def test_viewpoint_grid_spacing_and_orientation(tiny_cfg: MissionConfig, tiny_scene: Scene) -> None:
    cfg, g = tiny_cfg, tiny_cfg.grid
    tilt = np.radians(cfg.camera.tilt_deg)
    for face in FACES:
        fr = tiny_scene.face_frame(face)
        poses = {
            (r, c): viewpoint_pose(cfg, tiny_scene, face, (r, c))
            for r in range(g.rows)
            for c in range(g.cols)
        }
        for (r, c), p in poses.items():
            R = p.rotation
            np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
            assert np.linalg.det(R) == pytest.approx(1.0)
            np.testing.assert_allclose(R[:, 0], fr.right, atol=1e-12)  # camera X = drone's right
            np.testing.assert_allclose(R[:, 2], -np.cos(tilt) * fr.normal - np.sin(tilt) * fr.up, atol=1e-12)
            assert R[2, 1] < 0  # camera Y (down in the image) points downwards
            assert (p.translation - fr.center) @ fr.normal == pytest.approx(cfg.camera.standoff_m)
            if c + 1 < g.cols:
                step = poses[(r, c + 1)].translation - p.translation
                np.testing.assert_allclose(step, g.cell_m * fr.right, atol=1e-12)
            if r + 1 < g.rows:
                step = poses[(r + 1, c)].translation - p.translation
                np.testing.assert_allclose(step, [0, 0, -g.cell_m], atol=1e-12)
        # centred horizontally on the face
        mean = np.mean([p.translation for p in poses.values()], axis=0)
        assert (mean - fr.center) @ fr.right == pytest.approx(0.0, abs=1e-12)
    assert len(all_viewpoints(cfg, tiny_scene)) == 4 * g.rows * g.cols


def test_grid_centre_looks_at_mid_height(tiny_scene: Scene) -> None:
    cfg = preset("tiny").replace(grid=GridConfig(rows=3, cols=3, cell_m=0.5))
    p = viewpoint_pose(cfg, tiny_scene, "-y", (1, 1))
    fr = tiny_scene.face_frame("-y")
    axis = p.rotation[:, 2]
    s = ((fr.center - p.translation) @ fr.normal) / (axis @ fr.normal)
    np.testing.assert_allclose(p.translation + s * axis, fr.center, atol=1e-12)


def test_grid_is_raised_above_the_minimum_altitude(tiny_cfg: MissionConfig) -> None:
    low = SceneConfig(boxes=(BoxSpec(center=(0, 0, 0.1), size=(1, 1, 0.2)),), ground_size_m=6.0)
    cfg = tiny_cfg.replace(
        scene=low, camera=dataclasses.replace(tiny_cfg.camera, tilt_deg=0.0), grid=GridConfig(4, 2, 0.5)
    )
    scene = build_scene(cfg)
    zs = [viewpoint_pose(cfg, scene, "+x", (r, 0)).translation[2] for r in range(4)]
    assert min(zs) == pytest.approx(0.3)
    assert zs == sorted(zs, reverse=True)


def test_bad_viewpoints_are_refused(tiny_cfg: MissionConfig, tiny_scene: Scene) -> None:
    with pytest.raises(ConfigError, match="outside the grid"):
        viewpoint_pose(tiny_cfg, tiny_scene, "+x", (tiny_cfg.grid.rows, 0))
    with pytest.raises(ConfigError, match="unknown face"):
        viewpoint_pose(tiny_cfg, tiny_scene, "x", (0, 0))
    with pytest.raises(ConfigError, match="not adjacent"):
        corner_transition_poses(tiny_cfg, tiny_scene, "+x", "-x", 3)


def test_jittered_pose() -> None:
    base = Pose(np.eye(3), np.array([1.0, 2.0, 3.0]))
    assert jittered_pose(base, np.random.default_rng(0), 0.0, 0.0) == base
    a = jittered_pose(base, np.random.default_rng(5), 0.02, 0.5)
    b = jittered_pose(base, np.random.default_rng(5), 0.02, 0.5)
    assert a == b and a != base
    np.testing.assert_allclose(a.rotation.T @ a.rotation, np.eye(3), atol=1e-12)
    many = [jittered_pose(base, np.random.default_rng(i), 0.02, 0.5) for i in range(300)]
    dt = np.array([p.translation - base.translation for p in many])
    assert dt.std() == pytest.approx(0.02, rel=0.15)
    ang = np.degrees([np.arccos(np.clip((np.trace(p.rotation) - 1) / 2, -1, 1)) for p in many])
    assert 0.2 < np.median(ang) < 1.5


def test_corner_transition_poses_look_at_the_edge(tiny_cfg: MissionConfig, tiny_scene: Scene) -> None:
    poses = corner_transition_poses(tiny_cfg, tiny_scene, "+x", "+y", 5)
    lo, hi = tiny_scene.bbox_lo, tiny_scene.bbox_hi
    edge = np.array([hi[0], hi[1], (lo[2] + hi[2]) / 2])
    for p in poses:
        to_edge = edge - p.translation
        np.testing.assert_allclose(p.rotation[:, 2], to_edge / np.linalg.norm(to_edge), atol=1e-12)
        assert np.hypot(*to_edge[:2]) == pytest.approx(tiny_cfg.camera.standoff_m)
        assert abs(p.rotation[2, 0]) < 1e-12  # no roll: camera X stays horizontal
    np.testing.assert_allclose((poses[0].translation - edge)[:2], [tiny_cfg.camera.standoff_m, 0], atol=1e-12)
    np.testing.assert_allclose(
        (poses[-1].translation - edge)[:2], [0, tiny_cfg.camera.standoff_m], atol=1e-12
    )


# ----------------------------------------------------------------------------- renderer


def test_render_shape_and_determinism(tiny_cfg: MissionConfig, tiny_renderer: Renderer) -> None:
    pose = viewpoint_pose(tiny_cfg, tiny_renderer.scene, "+x", (0, 1))
    img = tiny_renderer.render(pose)
    assert img.shape == (120, 160, 3) and img.dtype == np.uint8
    build_textures.cache_clear()
    again = Renderer(build_scene(tiny_cfg), tiny_cfg.camera).render(pose)
    assert np.array_equal(img, again)
    other = tiny_renderer.render(viewpoint_pose(tiny_cfg, tiny_renderer.scene, "+y", (0, 1)))
    assert np.abs(img.astype(int) - other.astype(int)).mean() > 10


def test_pixel_rays_follow_the_colmap_convention(tiny_cfg: MissionConfig, tiny_renderer: Renderer) -> None:
    pose = viewpoint_pose(tiny_cfg, tiny_renderer.scene, "+x", (1, 0))
    hits = tiny_renderer.raycast(pose)
    seen = hits.surface >= 0
    assert seen.mean() > 0.95
    v, u = np.nonzero(seen)
    uv, z = project_points(tiny_cfg.camera, pose, hits.points[v, u])
    # every world point seen through pixel (v, u) projects onto that pixel's centre
    np.testing.assert_allclose(uv, np.stack([u + 0.5, v + 0.5], axis=1), atol=1e-6)
    np.testing.assert_allclose(z, hits.depth[v, u], rtol=1e-9)
    # the optical axis projects onto the principal point
    on_axis = pose.translation + 3.0 * pose.rotation[:, 2]
    uv0, _ = project_points(tiny_cfg.camera, pose, on_axis)
    np.testing.assert_allclose(uv0[0], [tiny_cfg.camera.cx, tiny_cfg.camera.cy], atol=1e-9)


def test_box_edge_projects_where_the_picture_changes(
    tiny_cfg: MissionConfig, tiny_renderer: Renderer
) -> None:
    scene = tiny_renderer.scene
    pose = viewpoint_pose(tiny_cfg, scene, "+x", (1, 1))
    hits = tiny_renderer.raycast(pose)
    # the vertical front edges of the big box, at a quarter of its height
    lo, hi = scene.box_lo[0], scene.box_hi[0]
    z = lo[2] + 0.25 * (hi[2] - lo[2])
    front = "box 0 +x"
    for y, outside_du in ((lo[1], -1.5), (hi[1], 1.5)):
        ((u, v),) = project_points(tiny_cfg.camera, pose, [hi[0], y, z])[0]
        row = int(np.floor(v))
        inside = hits.surface[row, int(np.floor(u - outside_du))]
        beyond = hits.surface[row, int(np.floor(u + outside_du))]
        assert tiny_renderer.surface_name(int(inside)) == front
        assert tiny_renderer.surface_name(int(beyond)) != front
    # the corner point is hit at its projected depth through its own pixel
    corner = np.array([hi[0], 0.0, hi[2] - 0.01])
    ((u, v),) = project_points(tiny_cfg.camera, pose, corner)[0]
    d = hits.depth[int(v), int(u)]
    depth = (corner - pose.translation) @ pose.rotation[:, 2]
    assert d == pytest.approx(depth, abs=0.05)


def test_supersampling_keeps_the_picture(tiny_cfg: MissionConfig, tiny_renderer: Renderer) -> None:
    pose = viewpoint_pose(tiny_cfg, tiny_renderer.scene, "-y", (1, 2))
    plain = tiny_renderer.render(pose).astype(float)
    ss = Renderer(tiny_renderer.scene, tiny_cfg.camera, supersample=2).render(pose).astype(float)
    assert ss.shape == plain.shape
    assert np.abs(ss - plain).mean() < 12
    assert np.abs(ss - plain).mean() > 0


def test_featureless_scene_renders_one_flat_grey(tiny_cfg: MissionConfig) -> None:
    cfg = tiny_cfg.replace(scene=dataclasses.replace(tiny_cfg.scene, featureless=True))
    scene = build_scene(cfg)
    r = Renderer(scene, cfg.camera)
    for face in ("+x", "+y"):
        img = r.render(viewpoint_pose(cfg, scene, face, (0, 0)))
        assert (img == img[0, 0]).all()
    assert (r.raycast(viewpoint_pose(cfg, scene, "+x", (0, 0))).surface >= 0).any()


def test_faces_are_shaded_differently(tiny_cfg: MissionConfig, tiny_scene: Scene) -> None:
    r = Renderer(tiny_scene, tiny_cfg.camera)
    shades = {r.surface_name(i): s.shade for i, s in enumerate(r._surfaces)}
    vertical = [shades[f"box 0 {f}"] for f in FACES]
    assert len(set(vertical)) == 4
    flat = Renderer(tiny_scene, tiny_cfg.camera, shading=False)
    assert {s.shade for s in flat._surfaces} == {1.0}


def test_renderer_refuses_bad_supersample(tiny_cfg: MissionConfig, tiny_scene: Scene) -> None:
    with pytest.raises(ConfigError, match="supersample"):
        Renderer(tiny_scene, tiny_cfg.camera, supersample=0)


# ----------------------------------------------------------------------------- view cache


def test_view_cache_variants(tiny_cfg: MissionConfig, tiny_scene: Scene, tiny_renderer: Renderer) -> None:
    cache = ViewCache(tiny_cfg, tiny_scene, tiny_renderer)
    n = tiny_cfg.scene.jitter_variants
    assert n >= 3
    img0, pose0 = cache.get("+y", (1, 2), 0)
    assert pose0 == viewpoint_pose(tiny_cfg, tiny_scene, "+y", (1, 2))
    assert np.array_equal(img0, tiny_renderer.render(pose0))
    assert not img0.flags.writeable
    variants = [cache.get("+y", (1, 2), k) for k in range(n)]
    poses = [p for _, p in variants]
    assert all(a != b for a, b in itertools.combinations(poses, 2))
    assert all(not np.array_equal(variants[0][0], im) for im, _ in variants[1:])
    moved = [np.linalg.norm(p.translation - pose0.translation) for p in poses[1:]]
    assert max(moved) < 6 * tiny_cfg.scene.pose_jitter_m * np.sqrt(3)
    # cached: the same arrays come back, and a fresh cache reproduces them
    again, _ = cache.get("+y", (1, 2), 1)
    assert again is variants[1][0]
    assert cache.hits >= 1 and cache.misses == n
    fresh = ViewCache(tiny_cfg, tiny_scene, tiny_renderer)
    assert fresh.pose("+y", (1, 2), 2) == poses[2]
    with pytest.raises(ConfigError, match="jitter variant"):
        cache.get("+y", (1, 2), n)


def test_view_cache_without_jitter_gives_variant_zero(
    tiny_cfg: MissionConfig, tiny_renderer: Renderer
) -> None:
    still = dataclasses.replace(tiny_cfg.scene, pose_jitter_m=0.0, pose_jitter_deg=0.0)
    cfg = tiny_cfg.replace(scene=still)
    cache = ViewCache(cfg, tiny_renderer.scene, tiny_renderer)
    img0, pose0 = cache.get("+x", (0, 0), 0)
    for k in range(1, cfg.scene.jitter_variants):
        img, pose = cache.get("+x", (0, 0), k)
        assert img is img0 and pose == pose0
    assert len(cache) == 1


def test_view_cache_bounded_memory(
    tiny_cfg: MissionConfig, tiny_scene: Scene, tiny_renderer: Renderer
) -> None:
    cache = ViewCache(tiny_cfg, tiny_scene, tiny_renderer, max_items=2)
    first, _ = cache.get("+x", (0, 0))
    cache.get("+x", (0, 1))
    cache.get("+x", (0, 2))
    assert len(cache) == 2
    again, _ = cache.get("+x", (0, 0))
    assert again is not first and np.array_equal(again, first)


def test_renderer_uses_the_configured_intrinsics() -> None:
    cam = CameraConfig(width=32, height=24, fx=20.0, fy=22.0, cx=16.0, cy=12.0)
    cfg = preset("tiny").replace(camera=cam)
    scene = build_scene(cfg)
    r = Renderer(scene, cam)
    pose = viewpoint_pose(cfg, scene, "-x", (0, 0))
    assert r.render(pose).shape == (24, 32, 3)
    hits = r.raycast(pose)
    v, u = 5, 7
    uv, _ = project_points(cam, pose, hits.points[v, u])
    np.testing.assert_allclose(uv[0], [u + 0.5, v + 0.5], atol=1e-6)


def test_rays_along_world_axes_render_without_warnings(tiny_cfg: MissionConfig) -> None:
    # tilt 0 and a principal point on a pixel centre: some rays have exact zero components
    cam = CameraConfig(width=32, height=24, fx=20.0, fy=20.0, cx=16.5, cy=12.5, tilt_deg=0.0)
    cfg = tiny_cfg.replace(camera=cam)
    scene = build_scene(cfg)
    r = Renderer(scene, cam)
    pose = viewpoint_pose(cfg, scene, "+x", (0, 1))
    assert r.render(pose).shape == (24, 32, 3)
    hits = r.raycast(pose)
    assert np.isfinite(hits.depth[12, 16])
    np.testing.assert_allclose(hits.points[12, 16, 1:], pose.translation[1:], atol=1e-12)


def test_textures_appear_upright_and_unmirrored(tiny_cfg: MissionConfig) -> None:
    one = SceneConfig(boxes=(BoxSpec(center=(0, 0, 1.0), size=(1.6, 1.2, 2.0)),), ground_size_m=8.0)
    cfg = tiny_cfg.replace(scene=one)
    scene = build_scene(cfg)
    faces = {}
    for key, t in scene.textures.faces.items():
        h, w = t.image.shape[:2]
        img = np.full((h, w, 3), 50, dtype=np.uint8)
        img[:, : w // 2, 0] = 250  # red on the left half as the viewer sees it
        img[: h // 2, :, 1] = 250  # green on the top half
        faces[key] = Texture(img, "test pattern")
    scene = scene.with_textures(dataclasses.replace(scene.textures, faces=faces))
    r = Renderer(scene, cfg.camera, shading=False)
    cx, cy = int(cfg.camera.cx), int(cfg.camera.cy)
    for face in FACES:
        fr = scene.face_frame(face)
        pose = Pose(look_rotation(-fr.normal), fr.center + 2.0 * fr.normal)
        img = r.render(pose).astype(int)
        assert img[cy, cx - 10, 0] > 200 and img[cy, cx + 10, 0] < 100, face
        assert img[cy - 10, cx, 1] > 200 and img[cy + 10, cx, 1] < 100, face


def test_a_texture_that_is_not_rgb_bytes_is_refused_by_the_renderer(tiny_cfg: MissionConfig) -> None:
    scene = build_scene(tiny_cfg)
    key, t = next(iter(scene.textures.faces.items()))
    h, w = t.image.shape[:2]
    for bad in (np.zeros((h, w, 4), np.uint8), np.zeros((h, w), np.uint8), np.zeros((h, w, 3), np.float32)):
        faces = dict(scene.textures.faces) | {key: Texture(bad, "bad")}
        odd = scene.with_textures(dataclasses.replace(scene.textures, faces=faces))
        with pytest.raises(ValueError, match=r"want uint8 \(height, width, 3\)"):
            Renderer(odd, tiny_cfg.camera)


def _patchy_features() -> dict[tuple[str, int, int], np.ndarray]:
    from dmarl.features import cv
    from dmarl.world.render import ViewCache

    cfg = preset("patchy")
    views = ViewCache(cfg, build_scene(cfg))
    return {
        (d.face, r, c): cv.extract_orb(np.asarray(views.get(d.face, (r, c))[0]), cfg.episode.n_features)[1]
        for d in cfg.drones
        for r in range(3)
        for c in range(3)
    }


def test_patchy_is_uneven_so_where_a_drone_goes_decides_what_it_finds() -> None:
    """The preset's premise: a plain lower wall gives few features, photo crates many, bricks
    repeat; within the 5-picture budget, climbing first finds more than the sweep on both faces."""
    from dmarl.features.novelty import DescriptorDatabase

    feats = _patchy_features()
    cfg = preset("patchy")
    assert cfg.episode.max_pictures == 5 < cfg.grid.cells
    assert len(feats[("+x", 2, 1)]) < 100 < 400 < len(feats[("+x", 0, 1)])  # plain wall vs crates

    def found(face: str, path: list[tuple[int, int]]) -> int:
        db = DescriptorDatabase(cfg.reward.hamming_threshold)
        return sum(int(db.check_and_add(feats[(face, r, c)]).sum()) for r, c in path)

    sweep = [(2, 0), (2, 1), (2, 2), (1, 2), (1, 1)]
    climb = [(2, 0), (1, 0), (0, 0), (0, 1), (0, 2)]
    for face in ("+x", "+y"):
        assert found(face, climb) > 1.2 * found(face, sweep)
    db = DescriptorDatabase(cfg.reward.hamming_threshold)  # bricks: the second look is old news
    first = int(db.check_and_add(feats[("+y", 2, 0)]).sum())
    again = int(db.check_and_add(feats[("+y", 2, 1)]).sum())
    assert first > 400 and again < first / 3


def test_surface_kinds_do_not_change_the_photo_faces_of_a_scene() -> None:
    from dmarl.world.textures import build_textures

    sc = preset("paper-boxes").scene
    plain = dataclasses.replace(
        sc, boxes=(sc.boxes[0], sc.boxes[1], dataclasses.replace(sc.boxes[2], texture="plain"))
    )
    a, b = build_textures(sc, 0), build_textures(plain, 0)
    for key, tex in a.faces.items():
        if key[0] != 2:
            assert np.array_equal(tex.image, b.faces[key].image)
        else:
            assert b.faces[key].origin == "plain painted wall"
    assert np.array_equal(a.ground.image, b.ground.image)


def test_sorted_unique_is_numpys_unique_bit_for_bit() -> None:
    """The scene and the renderer use it instead of np.unique (whose first call imports
    numpy.ma): the same values, the same dtype, -0.0 and 0.0 kept as np.unique keeps them."""
    from dmarl.world.scene import sorted_unique

    rng = np.random.default_rng(3)
    pool = np.array([-0.0, 0.0, 1.5, 2.25, -3.0, 1e-9, 7.0, np.inf, -np.inf])
    for _ in range(500):
        n = int(rng.integers(0, 40))
        for x in (rng.choice(pool, n), rng.integers(-5, 5, n).astype(np.int32), rng.normal(size=n)):
            want, got = np.unique(x), sorted_unique(x)
            assert got.dtype == want.dtype and got.tobytes() == want.tobytes()
    grid = rng.choice(pool, (4, 5))
    before = grid.copy()
    assert sorted_unique(grid).tobytes() == np.unique(grid).tobytes()
    assert grid.tobytes() == before.tobytes()  # the input is not sorted in place
