"""Viewpoint poses: the grid of camera poses in front of each face, jitter, corner views.

Role: pure geometry from (config, scene) to ``Pose`` (camera-to-world, OpenCV camera axes:
X right, Y down, Z forward; see ``dmarl.core.geometry``).

The grid of a face lies in the vertical plane parallel to the face at ``camera.standoff_m``
in front of it, centred on the face horizontally; neighbouring viewpoints are
``grid.cell_m`` apart, row 0 at the top, col 0 at the left as the drone sees the face. Every
camera looks at the face (optical axis along -normal, horizontally) pitched
``camera.tilt_deg`` down. Altitude: the grid's centre is placed at
``face_mid_height + standoff * tan(tilt)``, so the optical axis from the centre of the grid
hits the face at mid-height; if that would put the bottom row below ``MIN_ALTITUDE_M`` the
whole grid is raised until the bottom row is at ``MIN_ALTITUDE_M``.

Imports: numpy, dmarl.config, dmarl.core.geometry, dmarl.errors, dmarl.world.scene.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from dmarl.config import FACES, MissionConfig
from dmarl.core.geometry import Pose, rotation_about
from dmarl.errors import ConfigError
from dmarl.world.scene import Scene, check_face

F64 = npt.NDArray[np.float64]

MIN_ALTITUDE_M = 0.3
"""Lowest allowed viewpoint altitude, metres (a drone must stay clear of the ground)."""


def look_rotation(forward: npt.ArrayLike, up_hint: npt.ArrayLike = (0.0, 0.0, 1.0)) -> F64:
    """Camera-to-world rotation of a camera looking along ``forward`` with no roll:
    columns are the camera's X (right), Y (down) and Z (forward) axes in the world."""
    z = np.asarray(forward, dtype=np.float64)
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.asarray(up_hint, dtype=np.float64))
    nx = np.linalg.norm(x)
    if nx < 1e-9:
        raise ConfigError("camera looks straight along the up direction: expected a tilt below 90 degrees")
    x /= nx
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def grid_center_altitude(cfg: MissionConfig, scene: Scene) -> float:
    """Altitude of the grid's centre (the same on every face; see the module doc)."""
    lo, hi = scene.bbox_lo, scene.bbox_hi
    mid = float(lo[2] + hi[2]) / 2
    z = mid + cfg.camera.standoff_m * math.tan(math.radians(cfg.camera.tilt_deg))
    bottom = z - (cfg.grid.rows - 1) / 2 * cfg.grid.cell_m
    return z + max(0.0, MIN_ALTITUDE_M - bottom)


def _forward(normal: F64, tilt_deg: float) -> F64:
    t = math.radians(tilt_deg)
    return np.asarray(-math.cos(t) * normal + np.array([0.0, 0.0, -math.sin(t)]))


def viewpoint_pose(cfg: MissionConfig, scene: Scene, face: str, cell: tuple[int, int]) -> Pose:
    """Exact camera pose of viewpoint ``cell`` = (row, col) of ``face``."""
    check_face(face)
    row, col = cell
    if not (0 <= row < cfg.grid.rows and 0 <= col < cfg.grid.cols):
        raise ConfigError(
            f"cell {cell} is outside the grid: expected 0 <= row < {cfg.grid.rows}, "
            f"0 <= col < {cfg.grid.cols}"
        )
    fr = scene.face_frame(face)
    z = grid_center_altitude(cfg, scene) + ((cfg.grid.rows - 1) / 2 - row) * cfg.grid.cell_m
    lateral = (col - (cfg.grid.cols - 1) / 2) * cfg.grid.cell_m
    pos = fr.center + cfg.camera.standoff_m * fr.normal + lateral * fr.right
    pos[2] = z
    return Pose(look_rotation(_forward(fr.normal, cfg.camera.tilt_deg)), pos)


def all_viewpoints(cfg: MissionConfig, scene: Scene) -> dict[tuple[str, int, int], Pose]:
    """Every viewpoint of every face, keyed (face, row, col)."""
    return {
        (f, r, c): viewpoint_pose(cfg, scene, f, (r, c))
        for f in FACES
        for r in range(cfg.grid.rows)
        for c in range(cfg.grid.cols)
    }


def jittered_pose(pose: Pose, rng: np.random.Generator, sigma_m: float, sigma_deg: float) -> Pose:
    """``pose`` with a Gaussian position error (sigma_m per axis) and a small attitude error
    (rotation vector with sigma_deg per axis, applied in the camera frame)."""
    if sigma_m < 0 or sigma_deg < 0:
        raise ConfigError(f"bad jitter sigma ({sigma_m} m, {sigma_deg} deg): expected values >= 0")
    dt = rng.normal(0.0, sigma_m, size=3) if sigma_m > 0 else np.zeros(3)
    rv = np.radians(rng.normal(0.0, sigma_deg, size=3)) if sigma_deg > 0 else np.zeros(3)
    angle = float(np.linalg.norm(rv))
    dr = rotation_about(rv / angle, angle) if angle > 0 else np.eye(3)
    return Pose(pose.rotation @ dr, pose.translation + dt)


def corner_transition_poses(cfg: MissionConfig, scene: Scene, face_a: str, face_b: str, n: int) -> list[Pose]:
    """``n`` poses on a horizontal arc around the vertical edge shared by two adjacent faces,
    from in front of ``face_a`` to in front of ``face_b``, for joining the two faces'
    pictures in a reconstruction.

    The arc is centred on the edge at radius ``camera.standoff_m`` and at the grid centre's
    altitude; each camera looks at the edge's mid-height point (so its pitch is the
    camera tilt) with no roll. With n >= 2 the ends lie exactly on the two faces' normal
    directions; with n = 1 the single pose is on the bisector.
    """
    check_face(face_a)
    check_face(face_b)
    na, nb = scene.face_frame(face_a).normal, scene.face_frame(face_b).normal
    if abs(float(na @ nb)) > 1e-9:
        raise ConfigError(
            f"faces {face_a} and {face_b} are not adjacent: expected two faces 90 degrees apart"
        )
    if n < 1:
        raise ConfigError(f"bad number of transition poses {n}: expected n >= 1")
    lo, hi = scene.bbox_lo, scene.bbox_hi
    edge = np.where(na + nb > 0, hi, lo)
    edge[2] = (lo[2] + hi[2]) / 2
    altitude = grid_center_altitude(cfg, scene)
    fractions = np.linspace(0.0, 1.0, n) if n > 1 else np.array([0.5])
    poses: list[Pose] = []
    for f in fractions:
        ang = float(f) * math.pi / 2
        direction = math.cos(ang) * na + math.sin(ang) * nb
        pos = edge + cfg.camera.standoff_m * direction
        pos[2] = altitude
        poses.append(Pose(look_rotation(edge - pos), pos))
    return poses
