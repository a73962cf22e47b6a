"""AirSim's frames and camera model, as pure functions (no I/O): shared by the AirSim link
and its emulator.

Frames:
- dmarl's world: right-handed, metres, Z up (``dmarl.core.geometry``).
- AirSim's global NED frame: X north, Y east, Z down, origin at the PlayerStart of the map.
  dmarl's world origin is AirSim's origin and its axes map as N = x, E = -y, D = -z (a
  rotation of 180 degrees about x: ``WORLD_FROM_NED``, its own inverse).
- A vehicle's frame: AirSim gives and takes every position of a multirotor (moveToPosition,
  kinematics) in NED *relative to the vehicle's spawn point*, its X, Y, Z in settings.json.
  So local NED = global NED - spawn.
- Body frame FRD (X forward, Y right, Z down); a vehicle's orientation is the body-to-NED
  quaternion (w, x, y, z). A camera's orientation is relative to the body; at zero pitch the
  optical frame (OpenCV: X right, Y down, Z forward) is body (Y, Z, X). AirSim's pitch is
  about body Y, negative looks down.

Camera: AirSim renders a pinhole camera with square pixels and its principal point at the
centre, set by the horizontal field of view ``FOV_Degrees`` and the size ``Width`` x
``Height``: fx = fy = W / (2 tan(FOV / 2)), cx = W / 2, cy = H / 2.

Imports: numpy, dmarl.config, dmarl.core.geometry.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from dmarl.config import CameraConfig, MissionConfig
from dmarl.core.geometry import Pose, quat_xyzw_to_matrix

F64 = npt.NDArray[np.float64]

WORLD_FROM_NED: F64 = np.diag([1.0, -1.0, -1.0])
"""Rotation from AirSim's NED axes to dmarl's world axes (and back: it is its own inverse)."""
BODY_FROM_OPTICAL0: F64 = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
"""Optical (X right, Y down, Z forward) to body FRD axes for a camera at zero pitch."""
INTRINSICS_TOLERANCE_PX = 0.5
"""Largest difference between the mission's intrinsics and AirSim's camera, pixels."""


def world_to_local_ned(p_world: npt.ArrayLike, spawn_ned: npt.ArrayLike) -> F64:
    """A world point as a vehicle's local NED position (relative to its spawn)."""
    return np.asarray(WORLD_FROM_NED @ np.asarray(p_world, dtype=np.float64) - np.asarray(spawn_ned, float))


def local_ned_to_world(p_ned: npt.ArrayLike, spawn_ned: npt.ArrayLike) -> F64:
    """A vehicle's local NED position as a world point."""
    return np.asarray(WORLD_FROM_NED @ (np.asarray(p_ned, dtype=np.float64) + np.asarray(spawn_ned, float)))


def yaw_deg_facing(direction_world: npt.ArrayLike) -> float:
    """AirSim yaw (degrees, from north toward east) of a vehicle whose nose points along the
    horizontal part of ``direction_world``."""
    d = np.asarray(direction_world, dtype=np.float64)
    north, east = d[0], -d[1]
    return math.degrees(math.atan2(east, north))


def quat_wxyz_from_yaw_pitch(
    yaw_deg: float = 0.0, pitch_deg: float = 0.0
) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of yaw about Z then pitch about Y (no roll), as AirSim's
    ``to_quaternion(pitch, 0, yaw)``."""
    cy, sy = math.cos(math.radians(yaw_deg) / 2), math.sin(math.radians(yaw_deg) / 2)
    cp, sp = math.cos(math.radians(pitch_deg) / 2), math.sin(math.radians(pitch_deg) / 2)
    return (cy * cp, -sy * sp, cy * sp, sy * cp)


def rotation_wxyz(q: tuple[float, float, float, float] | npt.ArrayLike) -> F64:
    w, x, y, z = (float(v) for v in np.asarray(q, dtype=np.float64).reshape(4))
    return quat_xyzw_to_matrix(np.array([x, y, z, w]))


def camera_pose_world(
    position_ned: npt.ArrayLike,
    vehicle_wxyz: npt.ArrayLike,
    camera_wxyz: npt.ArrayLike,
    spawn_ned: npt.ArrayLike,
) -> Pose:
    """dmarl camera-to-world pose of a camera mounted at the vehicle's centre with the
    body-relative orientation ``camera_wxyz``, the vehicle at local NED ``position_ned`` with
    orientation ``vehicle_wxyz`` (body to NED)."""
    r_ned_body = rotation_wxyz(vehicle_wxyz)
    r_body_cam = rotation_wxyz(camera_wxyz) @ BODY_FROM_OPTICAL0
    return Pose(WORLD_FROM_NED @ r_ned_body @ r_body_cam, local_ned_to_world(position_ned, spawn_ned))


def intrinsics_from_fov(width: int, height: int, fov_deg: float) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) of AirSim's camera of horizontal field of view ``fov_deg``."""
    f = width / (2.0 * math.tan(math.radians(fov_deg) / 2.0))
    return (f, f, width / 2.0, height / 2.0)


def fov_deg_of(camera: CameraConfig) -> float:
    """The horizontal FOV that gives ``camera``'s fx at its width."""
    return math.degrees(2.0 * math.atan(camera.width / (2.0 * camera.fx)))


def intrinsics_mismatch(camera: CameraConfig, width: int, height: int, fov_deg: float) -> str | None:
    """Why AirSim's camera (size, FOV) does not match the mission's, or None when it does."""
    fx, fy, cx, cy = intrinsics_from_fov(width, height, fov_deg)
    got = (camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy)
    want = (width, height, fx, fy, cx, cy)
    if (width, height) != (camera.width, camera.height) or any(
        abs(a - b) > INTRINSICS_TOLERANCE_PX for a, b in zip(got[2:], want[2:], strict=True)
    ):
        return (
            f"AirSim's camera is {width}x{height} with FOV {fov_deg:g} degrees (fx = fy = {fx:.2f}, "
            f"cx = {cx:g}, cy = {cy:g}); the mission's camera is {camera.width}x{camera.height}, "
            f"fx {camera.fx:g}, fy {camera.fy:g}, cx {camera.cx:g}, cy {camera.cy:g}: set the "
            f"camera's CaptureSettings in settings.json to Width {camera.width}, Height {camera.height}, "
            f"FOV_Degrees {fov_deg_of(camera):.4f} (with fx = fy, cx = width/2, cy = height/2)"
        )
    return None


def settings_json(cfg: MissionConfig, camera_name: str = "front_center") -> dict[str, Any]:
    """An AirSim settings.json (as a dict) matching a mission: one SimpleFlight multirotor
    per AirSim drone (every drone when none has ``link = "airsim"``), named and placed as the
    config says, its camera of the mission's size and FOV, pitched ``camera.tilt_deg`` down,
    and the drones' RPC port when they share one."""
    cam = cfg.camera
    drones = [d for d in cfg.drones if d.link == "airsim"] or list(cfg.drones)
    capture = {
        "ImageType": 0,
        "Width": cam.width,
        "Height": cam.height,
        "FOV_Degrees": round(fov_deg_of(cam), 6),
    }
    vehicles: dict[str, Any] = {}
    for d in drones:
        x, y, z = d.spawn_ned
        vehicles[d.vehicle or d.name] = {
            "VehicleType": "SimpleFlight",
            "X": x,
            "Y": y,
            "Z": z,
            "Cameras": {
                camera_name: {
                    "CaptureSettings": [capture],
                    "X": 0.0,
                    "Y": 0.0,
                    "Z": 0.0,
                    "Pitch": -cam.tilt_deg,
                    "Roll": 0.0,
                    "Yaw": 0.0,
                }
            },
        }
    settings: dict[str, Any] = {"SettingsVersion": 2.0, "SimMode": "Multirotor", "Vehicles": vehicles}
    ports = {d.airsim_address()[1] for d in drones if d.link == "airsim"}
    if len(ports) == 1:
        settings["ApiServerPort"] = ports.pop()
    return settings
