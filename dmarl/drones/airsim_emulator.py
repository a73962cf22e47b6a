"""A stand-in for AirSim's RPC server (``dmarl emulate airsim``): the only module that imports
msgpack.

It speaks msgpack-rpc (requests ``[0, msgid, method, params]``, replies ``[1, msgid, error,
result]``) over TCP on a loopback address, and answers the calls the AirSim link makes, with
AirSim's names, arguments and reply structures (the maps cosysairsim's types read):
``ping``, ``listVehicles``, ``enableApiControl``, ``armDisarm``, ``takeoff``,
``moveToPosition``, ``land``, ``hover``, ``getMultirotorState``, ``simGetCameraInfo``,
``simSetCameraPose``, ``simGetImages`` (uncompressed Scene, BGR as AirSim sends it), and a few
harmless others. One vehicle per drone of the mission config (named ``vehicle`` or the drone's
name; ``""`` is the first), spawned at ``spawn_ned``; its camera has the mission's size and
the FOV of its fx (``airsim_frames.fov_deg_of``), pitched ``camera.tilt_deg`` down. Moves
complete at once, exactly on target; pictures come from dmarl's own renderer of the mission's
scene from the camera pose the vehicle's state gives.

Faults: ``hang_moves_after=N`` leaves every moveToPosition after the N-th one unanswered
(the vehicle does not move), like a move that never completes. ``lifetime_s`` bounds how long
it serves. Imports: the standard library, numpy, msgpack, dmarl.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from dmarl.config import CameraConfig, MissionConfig
from dmarl.drones import airsim_frames as frames
from dmarl.errors import ConfigError

LOOPBACK = ("127.0.0.1", "::1", "localhost")
TAKEOFF_ALTITUDE_M = 3.0
"""AirSim's take-off climbs about 3 m above the ground."""
_HANG = object()


def _vec(x: float, y: float, z: float) -> dict[str, float]:
    return {"x_val": float(x), "y_val": float(y), "z_val": float(z)}


def _quat(q: tuple[float, float, float, float]) -> dict[str, float]:
    w, x, y, z = q
    return {"w_val": float(w), "x_val": float(x), "y_val": float(y), "z_val": float(z)}


@dataclass
class _Vehicle:
    name: str
    spawn_ned: tuple[float, float, float]
    camera_wxyz: tuple[float, float, float, float]
    position: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    yaw_deg: float = 0.0
    api_control: bool = False
    armed: bool = False
    flying: bool = False

    def orientation(self) -> tuple[float, float, float, float]:
        return frames.quat_wxyz_from_yaw_pitch(self.yaw_deg, 0.0)


class AirSimEmulator:
    """The emulated server's state and its answers (``handle``); ``serve`` runs it on TCP."""

    def __init__(self, cfg: MissionConfig, hang_moves_after: int | None = None) -> None:
        from dmarl.world.render import Renderer
        from dmarl.world.scene import build_scene

        self.cfg = cfg
        cam = cfg.camera
        self.fov_deg = frames.fov_deg_of(cam)
        fx, fy, cx, cy = frames.intrinsics_from_fov(cam.width, cam.height, self.fov_deg)
        self.camera = CameraConfig(
            width=cam.width, height=cam.height, fx=fx, fy=fy, cx=cx, cy=cy, tilt_deg=cam.tilt_deg,
            standoff_m=cam.standoff_m, jpeg_quality=cam.jpeg_quality,
        )  # fmt: skip
        self.renderer = Renderer(build_scene(cfg), self.camera)
        drones = [d for d in cfg.drones if d.link == "airsim"] or list(cfg.drones)
        tilt = frames.quat_wxyz_from_yaw_pitch(0.0, -cam.tilt_deg)
        self.vehicles = {
            (d.vehicle or d.name): _Vehicle(d.vehicle or d.name, d.spawn_ned, tilt) for d in drones
        }
        self.hang_moves_after = hang_moves_after
        self.moves = 0
        self.calls: list[str] = []
        self._lock = threading.Lock()
        self._handlers: dict[str, Callable[..., Any]] = {
            "ping": lambda: True,
            "getServerVersion": lambda: 4,
            "getMinRequiredClientVersion": lambda: 4,
            "listVehicles": lambda: list(self.vehicles),
            "enableApiControl": self._enable_api_control,
            "isApiControlEnabled": lambda v="": self._vehicle(v).api_control,
            "armDisarm": self._arm_disarm,
            "takeoff": self._takeoff,
            "moveToPosition": self._move_to_position,
            "land": self._land,
            "hover": lambda v="": True,
            "cancelLastTask": lambda v="": None,
            "getMultirotorState": self._state,
            "simGetGroundTruthKinematics": lambda v="": self._kinematics(self._vehicle(v)),
            "simGetCameraInfo": self._camera_info,
            "simSetCameraPose": self._set_camera_pose,
            "simGetImages": self._images,
        }

    # ------------------------------------------------------------------ the answers

    def handle(self, method: str, params: list[Any]) -> Any:
        """The result of one call, ``_HANG`` for none; raises RuntimeError with AirSim's message."""
        fn = self._handlers.get(method)
        if fn is None:
            raise RuntimeError(
                f"rpclib: server could not find function '{method}' with argument count {len(params)}."
            )
        with self._lock:
            self.calls.append(method)
            try:
                return fn(*params)
            except TypeError:
                raise RuntimeError(
                    f"rpclib: function '{method}' was called with a wrong argument count {len(params)}."
                ) from None

    def _vehicle(self, name: str) -> _Vehicle:
        if name == "":
            return next(iter(self.vehicles.values()))
        try:
            return self.vehicles[name]
        except KeyError:
            raise RuntimeError(
                f"Vehicle API for '{name}' is not available. This could either because this is "
                "simulation-only API or this vehicle does not exist"
            ) from None

    def _enable_api_control(self, enabled: bool, v: str = "") -> None:
        self._vehicle(v).api_control = bool(enabled)

    def _arm_disarm(self, arm: bool, v: str = "") -> bool:
        veh = self._vehicle(v)
        veh.armed = bool(arm)
        return True

    def _need_control(self, veh: _Vehicle) -> None:
        if not veh.api_control:
            raise RuntimeError(
                f"Vehicle cannot be controlled because EnableApiControl call was not made for '{veh.name}'"
            )
        if not veh.armed:
            raise RuntimeError(f"Vehicle '{veh.name}' is not armed")

    def _takeoff(self, timeout_s: float, v: str = "") -> bool:
        veh = self._vehicle(v)
        self._need_control(veh)
        if not veh.flying:
            veh.position[2] = -TAKEOFF_ALTITUDE_M
            veh.flying = True
        return True

    def _move_to_position(
        self, x: float, y: float, z: float, velocity: float, timeout_s: float, drivetrain: int,
        yaw_mode: dict[str, Any], lookahead: float, adaptive_lookahead: float, v: str = "",
    ) -> Any:  # fmt: skip
        veh = self._vehicle(v)
        self._need_control(veh)
        self.moves += 1
        if self.hang_moves_after is not None and self.moves > self.hang_moves_after:
            return _HANG
        veh.position = [float(x), float(y), float(z)]
        if not yaw_mode.get("is_rate", True):
            veh.yaw_deg = float(yaw_mode.get("yaw_or_rate", 0.0))
        veh.flying = veh.position[2] < -0.05
        return True

    def _land(self, timeout_s: float, v: str = "") -> bool:
        veh = self._vehicle(v)
        veh.position[2] = 0.0
        veh.flying = False
        return True

    def _kinematics(self, veh: _Vehicle) -> dict[str, Any]:
        zero = _vec(0, 0, 0)
        return {
            "position": _vec(*veh.position),
            "orientation": _quat(veh.orientation()),
            "linear_velocity": zero,
            "angular_velocity": zero,
            "linear_acceleration": zero,
            "angular_acceleration": zero,
        }

    def _state(self, v: str = "") -> dict[str, Any]:
        veh = self._vehicle(v)
        return {
            "collision": {
                "has_collided": False,
                "normal": _vec(0, 0, 0),
                "impact_point": _vec(0, 0, 0),
                "position": _vec(0, 0, 0),
                "penetration_depth": 0.0,
                "time_stamp": 0,
                "object_name": "",
                "object_id": -1,
            },
            "kinematics_estimated": self._kinematics(veh),
            "gps_location": {"latitude": 47.641468, "longitude": -122.140165, "altitude": 122.0},
            "timestamp": time.time_ns(),
            "landed_state": 1 if veh.flying else 0,
            "ready": True,
            "ready_message": "",
            "can_arm": True,
        }

    def _camera_pose(self, veh: _Vehicle) -> Any:
        return frames.camera_pose_world(veh.position, veh.orientation(), veh.camera_wxyz, veh.spawn_ned)

    def _check_camera(self, name: str) -> None:
        if str(name) not in ("front_center", "0", ""):
            raise RuntimeError(f"Camera with name '{name}' doesn't exist in vehicle")

    def _camera_info(self, camera: str, v: str = "") -> dict[str, Any]:
        self._check_camera(camera)
        veh = self._vehicle(v)
        return {
            "pose": {"position": _vec(*veh.position), "orientation": _quat(veh.camera_wxyz)},
            "fov": self.fov_deg,
            "proj_mat": {"matrix": [[0.0] * 4 for _ in range(4)]},
        }

    def _set_camera_pose(self, camera: str, pose: dict[str, Any], v: str = "") -> None:
        self._check_camera(camera)
        o = pose["orientation"]
        self._vehicle(v).camera_wxyz = (
            float(o["w_val"]),
            float(o["x_val"]),
            float(o["y_val"]),
            float(o["z_val"]),
        )

    def _images(self, requests: list[dict[str, Any]], v: str = "") -> list[dict[str, Any]]:
        veh = self._vehicle(v)
        out = []
        for r in requests:
            self._check_camera(r.get("camera_name", "0"))
            if r.get("image_type", 0) != 0 or r.get("compress", True) or r.get("pixels_as_float", False):
                raise RuntimeError(
                    "this emulator serves uncompressed Scene pictures only (ImageType 0, compress false)"
                )
            rgb = self.renderer.render(self._camera_pose(veh))
            out.append({
                "image_data_uint8": np.ascontiguousarray(rgb[..., ::-1]).tobytes(),
                "image_data_float": [],
                "camera_position": _vec(*veh.position),
                "camera_orientation": _quat(veh.camera_wxyz),
                "time_stamp": time.time_ns(),
                "message": "",
                "pixels_as_float": False,
                "compress": False,
                "width": self.camera.width,
                "height": self.camera.height,
                "image_type": 0,
                "annotation_name": "",
            })  # fmt: skip
        return out

    # ------------------------------------------------------------------ the server

    def serve(
        self,
        port: int,
        host: str = "127.0.0.1",
        lifetime_s: float | None = None,
        on_listening: Callable[[str, int], None] | None = None,
        stop: threading.Event | None = None,
    ) -> None:
        """Answer clients on ``host:port`` (loopback only; port 0 picks a free one) until
        ``lifetime_s`` has passed or ``stop`` is set."""
        if host not in LOOPBACK:
            raise ConfigError(f"the AirSim emulator listens on loopback only (127.0.0.1 or ::1), not {host}")
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        server = socket.socket(family, socket.SOCK_STREAM)
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            server.bind((host, port))
        except OSError as e:
            server.close()
            raise ConfigError(f"cannot listen on {host}:{port}: {e.strerror or e}") from None
        server.listen(8)
        server.settimeout(0.2)
        if on_listening is not None:
            on_listening(host, int(server.getsockname()[1]))
        stop = stop if stop is not None else threading.Event()
        deadline = math.inf if lifetime_s is None else time.monotonic() + lifetime_s
        conns: list[socket.socket] = []
        try:
            while not stop.is_set() and time.monotonic() < deadline:
                try:
                    conn, _ = server.accept()
                except TimeoutError:
                    continue
                conns.append(conn)
                threading.Thread(target=self._session, args=(conn, stop), daemon=True).start()
        finally:
            server.close()
            for c in conns:
                c.close()

    def _session(self, conn: socket.socket, stop: threading.Event) -> None:
        unpacker = msgpack.Unpacker(raw=False)
        conn.settimeout(0.2)
        with conn:
            while not stop.is_set():
                try:
                    data = conn.recv(65536)
                except TimeoutError:
                    continue
                except OSError:
                    return
                if not data:
                    return
                unpacker.feed(data)
                for message in unpacker:
                    reply = self._reply(message)
                    if reply is not None:
                        try:
                            conn.sendall(msgpack.packb(reply, use_bin_type=True))
                        except OSError:
                            return

    def _reply(self, message: Any) -> list[Any] | None:
        if not isinstance(message, list) or len(message) != 4 or message[0] != 0:
            return None  # notifications and malformed messages get no reply
        _, msgid, method, params = message
        try:
            result = self.handle(str(method), list(params or []))
        except RuntimeError as e:
            return [1, msgid, str(e), None]
        except Exception as e:  # a bug of the emulator: answered, never a dead server
            return [1, msgid, f"emulator error: {type(e).__name__}: {e}", None]
        if result is _HANG:
            return None
        return [1, msgid, None, result]
