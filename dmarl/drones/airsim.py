"""The AirSim link (Microsoft AirSim or Cosys-AirSim), through the ``cosysairsim`` client: the
only module that imports cosysairsim and msgpackrpc.

What it does (frames: ``dmarl.drones.airsim_frames``):
- ``connect``: opens the RPC client, pings, checks the vehicle exists, enables API control,
  reads the camera's FOV (``simGetCameraInfo``) and its picture size (one ``simGetImages``) and
  refuses a camera whose true intrinsics differ from the mission's (LinkError naming the
  settings.json values to set); points the camera ``camera.tilt_deg`` down (``simSetCameraPose``).
- ``takeoff``: arms, takes off, then flies to the start cell's viewpoint.
- ``move``: ``moveToPositionAsync`` to the next cell's viewpoint, mapped into the vehicle's
  NED frame, nose toward the face, under AirSim's ``timeout_sec`` and a client-side deadline;
  the reported position must then be within ``position_tolerance_m`` of the target.
- ``capture``: one uncompressed Scene picture (``simGetImages``; AirSim sends BGR), its
  pose the camera pose from the kinematics AirSim reports (``getMultirotorState``).
- ``land``: ``landAsync``, then disarm and release API control.

Threads: msgpackrpc's client runs a tornado loop that belongs to the thread that made it,
and the safety layer runs every command in a fresh thread. So the client lives in one worker
thread of this link, every call is handed to it, and each waits at most its deadline
(LinkError after). A timed-out or closed connection marks the link out of contact.

Imports: numpy, cosysairsim and msgpackrpc (lazily, with a LinkError saying how to install
them), dmarl.
"""

from __future__ import annotations

import asyncio
import math
import queue
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from dmarl.config import ACTIONS, CameraConfig, GridConfig
from dmarl.core.geometry import Pose
from dmarl.core.grid import Cell
from dmarl.drones import airsim_frames as frames
from dmarl.drones.link import LinkStatus, Picture
from dmarl.drones.safety import geofence
from dmarl.errors import LinkError, SafetyViolation

T = TypeVar("T")
INSTALL_HINT = "pip install 'dmarl[airsim]' (or: pip install cosysairsim rpc-msgpack 'tornado>=6')"


@dataclass(frozen=True)
class AirSimParams:
    reply_timeout_s: int = 5
    """Any reply from AirSim, seconds (whole seconds: msgpackrpc counts its time-outs in them)."""
    takeoff_timeout_s: float = 20.0
    """Take-off, seconds (AirSim's timeout_sec; the client waits a reply time-out longer)."""
    move_timeout_s: float = 15.0
    """One move (and the flight to the start cell), seconds, as for take-off."""
    land_timeout_s: float = 30.0
    """Landing, seconds, as for take-off."""
    speed_m_s: float = 1.0
    """Speed of the moves, m/s."""
    position_tolerance_m: float = 0.25
    """Largest distance between a move's target and where AirSim reports the vehicle, metres."""
    camera_name: str = "front_center"
    """AirSim camera (settings.json ``Cameras`` key; '0' also names the front centre camera)."""


def _import_airsim() -> tuple[Any, Any]:
    """cosysairsim and msgpackrpc.error, or a LinkError saying what to install."""
    try:
        import cosysairsim
        import msgpackrpc.error
    except ImportError as e:
        raise LinkError(f"the airsim link needs the cosysairsim client ({e}): {INSTALL_HINT}") from None
    return cosysairsim, msgpackrpc.error


def _close_thread_loop() -> None:
    """Close the asyncio loop msgpackrpc made for this thread (if it made one)."""
    try:
        loop = asyncio.get_event_loop_policy().get_event_loop()
    except RuntimeError:
        return
    if not loop.is_running() and not loop.is_closed():
        pending = asyncio.all_tasks(loop)  # msgpackrpc's read loop of the closed connection
        for task in pending:
            task.cancel()
        if pending:
            loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
        loop.close()
    asyncio.set_event_loop(None)


class _Worker:
    """One thread that owns the RPC client; ``call`` hands it a function and waits."""

    def __init__(self, name: str) -> None:
        self._jobs: queue.Queue[tuple[Callable[[], Any], list[Any], threading.Event] | None] = queue.Queue()
        self._thread = threading.Thread(target=self._serve, name=f"dmarl airsim {name}", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                _close_thread_loop()
                return
            fn, out, done = job
            try:
                out.append((True, fn()))
            except BaseException as e:  # handed to the caller
                out.append((False, e))
            finally:
                done.set()

    def call(self, fn: Callable[[], T], timeout_s: float) -> tuple[bool, T]:
        """(finished, result); re-raises fn's exception; finished False after ``timeout_s``."""
        out: list[Any] = []
        done = threading.Event()
        self._jobs.put((fn, out, done))
        if not done.wait(timeout_s):
            return False, None  # type: ignore[return-value]
        ok, value = out[0]
        if not ok:
            raise value
        return True, value

    def stop(self) -> None:
        self._jobs.put(None)


class AirSimLink:
    """One AirSim multirotor flying the grid of ``face`` (implements ``DroneLink``).

    ``poses`` maps each cell to its viewpoint pose in dmarl's world; ``spawn_ned`` is where
    the vehicle spawned (settings.json X, Y, Z). Wrap it in ``SafeLink`` before flying.
    """

    kind = "airsim"

    def __init__(
        self,
        name: str,
        face: str,
        grid: GridConfig,
        camera: CameraConfig,
        poses: Callable[[Cell], Pose] | Mapping[Cell, Pose],
        host: str = "127.0.0.1",
        port: int = 41451,
        vehicle: str = "",
        spawn_ned: tuple[float, float, float] = (0.0, 0.0, 0.0),
        params: AirSimParams | None = None,
    ) -> None:
        self.name, self.face, self.grid, self.camera = name, face, grid, camera
        self.host, self.port, self.vehicle = host, int(port), vehicle
        self.spawn_ned = np.asarray(spawn_ned, dtype=np.float64)
        self.params = params if params is not None else AirSimParams()
        self._poses = poses
        self._airsim, self._rpc_errors = _import_airsim()
        self._worker: _Worker | None = None
        self._client: Any = None
        self._connected = False
        self._lost: str | None = None
        self._flying = False
        self._cell: Cell | None = None
        self._altitude_m: float | None = None
        self._camera_wxyz = frames.quat_wxyz_from_yaw_pitch(0.0, -float(camera.tilt_deg))
        self._yaw_deg = frames.yaw_deg_facing(self._pose((0, 0)).rotation[:, 2])

    @property
    def where(self) -> str:
        return f"AirSim at {self.host}:{self.port}" + (f" (vehicle {self.vehicle})" if self.vehicle else "")

    # ------------------------------------------------------------------ DroneLink

    def connect(self) -> None:
        if self._connected:
            return
        self._worker = _Worker(self.name)
        p, a, v = self.params, self._airsim, self.vehicle

        def make() -> None:
            self._client = a.MultirotorClient(ip=self.host, port=self.port, timeout_value=p.reply_timeout_s)

        self._rpc(make, "open the RPC client")
        if not self._rpc(lambda: self._client.ping(), "ping"):
            raise LinkError(f"{self.name}: {self.where} answered the ping with false")
        self._connected = True
        known = self._rpc(lambda: self._client.listVehicles(), "list the vehicles")
        if v and v not in known:
            raise LinkError(
                f"{self.name}: {self.where} has no vehicle {v!r} "
                f"(it has {', '.join(map(str, known)) or 'none'}): name it in settings.json's Vehicles"
            )
        self._rpc(lambda: self._client.enableApiControl(True, v), "enable API control")
        cam = p.camera_name
        info = self._rpc(lambda: self._client.simGetCameraInfo(cam, v), f"read camera {cam!r}")
        pose = a.Pose(a.Vector3r(0.0, 0.0, 0.0), a.Quaternionr(*self._camera_xyzw()))
        self._rpc(lambda: self._client.simSetCameraPose(cam, pose, v), f"pitch camera {cam!r}")
        image, _ = self._grab()
        problem = frames.intrinsics_mismatch(self.camera, image.shape[1], image.shape[0], float(info.fov))
        if problem is not None:
            raise LinkError(f"{self.name}: {problem}")
        self._read_state()

    def takeoff(self, start: Cell) -> None:
        self._need_connected("take off")
        if not 0 <= start[0] < self.grid.rows or not 0 <= start[1] < self.grid.cols:
            raise SafetyViolation(
                f"{self.name}: start cell {start} is outside the {self.grid.rows}x{self.grid.cols} grid"
            )
        p, v = self.params, self.vehicle
        if not self._flying:
            self._rpc(lambda: self._client.armDisarm(True, v), "arm")
            self._join(
                lambda: self._client.takeoffAsync(p.takeoff_timeout_s, v), p.takeoff_timeout_s, "take-off"
            )
            self._flying = True
        self._fly_to(start, f"fly to the start cell {start}")
        self._cell = start

    def move(self, action: int) -> Cell:
        self._need_connected("move")
        if self._cell is None:
            raise LinkError(f"{self.name}: move before take-off")
        target = geofence(self.grid, self._cell, action, self.name)
        self._fly_to(target, f"move {ACTIONS[int(action)]} to cell {target}")
        self._cell = target
        return target

    def capture(self, rng: np.random.Generator) -> Picture:
        """The camera's picture with the pose AirSim reports (``rng`` is unused)."""
        self._need_connected("capture")
        if self._cell is None:
            raise LinkError(f"{self.name}: capture before take-off")
        image, _ = self._grab()
        want = (self.camera.height, self.camera.width, 3)
        if image.shape != want:
            raise LinkError(
                f"{self.name}: AirSim sent a {image.shape} picture, the camera config says {want}"
            )
        position, orientation = self._read_state()
        pose = frames.camera_pose_world(position, orientation, self._camera_wxyz, self.spawn_ned)
        return Picture(image=image, pose=pose, variant=0)

    def land(self) -> None:
        if not self._connected or not self._flying:
            self._cell = None
            return
        p, v = self.params, self.vehicle
        self._join(lambda: self._client.landAsync(p.land_timeout_s, v), p.land_timeout_s, "landing")
        self._flying = False
        self._cell = None
        self._rpc(lambda: self._client.armDisarm(False, v), "disarm")

    def status(self) -> LinkStatus:
        return LinkStatus(
            connected=self._connected and self._lost is None,
            flying=self._flying,
            battery_pct=100.0,  # AirSim simulates no battery
            cell=self._cell if self._cell is not None else (-1, -1),
        )

    def close(self) -> None:
        try:
            if self._connected and self._flying and self._lost is None:
                self.land()
        finally:
            self._connected = False
            if self._worker is not None:
                worker, self._worker = self._worker, None
                client = self._client
                if client is not None:
                    worker.call(lambda: client.client.close(), 1.0)
                worker.stop()

    # ------------------------------------------------------------------ extras

    def cell_altitude_m(self, cell: Cell) -> float:
        """Altitude of a cell's viewpoint (world z)."""
        return float(self._pose(cell).translation[2])

    def measured_altitude_m(self) -> float | None:
        """World altitude of the vehicle as AirSim last reported it."""
        return self._altitude_m

    def cell_target_ned(self, cell: Cell) -> tuple[float, float, float]:
        """The vehicle's local NED target of a cell's viewpoint."""
        x, y, z = frames.world_to_local_ned(self._pose(cell).translation, self.spawn_ned)
        return float(x), float(y), float(z)

    # ------------------------------------------------------------------ internals

    def _camera_xyzw(self) -> tuple[float, float, float, float]:
        w, x, y, z = self._camera_wxyz
        return (x, y, z, w)

    def _pose(self, cell: Cell) -> Pose:
        try:
            return self._poses[cell] if isinstance(self._poses, Mapping) else self._poses(cell)
        except KeyError:
            raise LinkError(f"{self.name}: no viewpoint pose for cell {cell}") from None

    def _need_connected(self, doing: str) -> None:
        if not self._connected:
            raise LinkError(f"{self.name}: not connected; connect() before trying to {doing}")
        if self._lost is not None:
            raise LinkError(
                f"{self.name}: out of contact with {self.where} ({self._lost}); refusing to {doing}"
            )

    def _rpc(self, fn: Callable[[], T], what: str, wait_s: float | None = None) -> T:
        """``fn`` on the worker thread; any RPC failure becomes one LinkError line."""
        worker = self._worker
        if worker is None:
            raise LinkError(f"{self.name}: not connected; cannot {what}")
        # msgpackrpc expires a request 1-2 s after its countdown (a tick a second): wait past that
        limit = (wait_s if wait_s is not None else self.params.reply_timeout_s) + 3.0
        errors = self._rpc_errors
        try:
            finished, value = worker.call(fn, limit)
        except errors.TimeoutError:
            self._lost = f"no reply to {what}"
            raise LinkError(
                f"{self.name}: {what}: {self.where} did not answer within {self._deadline(wait_s):g} s"
            ) from None
        except errors.TransportError:
            self._lost = f"connection lost during {what}"
            raise LinkError(f"{self.name}: {what}: lost the connection to {self.where}") from None
        except errors.RPCError as e:
            message = e.args[0] if e.args else e
            if isinstance(message, (list, tuple)) and message:
                message = message[0]
            raise LinkError(f"{self.name}: {what}: {self.where} refused it: {message}") from None
        except OSError as e:
            self._lost = f"connection failed during {what}"
            raise LinkError(f"{self.name}: {what}: cannot reach {self.where} ({e.strerror or e})") from None
        if not finished:
            self._lost = f"no reply to {what}"
            raise LinkError(f"{self.name}: {what}: {self.where} did not answer within {limit:g} s")
        return value

    def _deadline(self, wait_s: float | None) -> float:
        return float(wait_s if wait_s is not None else self.params.reply_timeout_s)

    def _join(self, start: Callable[[], Any], airsim_timeout_s: float, what: str) -> Any:
        """Start an async AirSim command and wait for its reply: AirSim's own time-out plus a
        reply time-out, on the client (msgpackrpc counts whole seconds)."""
        wait_s = math.ceil(airsim_timeout_s) + self.params.reply_timeout_s

        def run() -> Any:
            future = start()
            future._timeout = wait_s  # msgpackrpc's per-request countdown, in seconds
            return future.get()

        return self._rpc(run, what, wait_s)

    def _fly_to(self, cell: Cell, what: str) -> None:
        p, v, a = self.params, self.vehicle, self._airsim
        x, y, z = self.cell_target_ned(cell)
        yaw = a.YawMode(False, self._yaw_deg)
        drivetrain = a.DrivetrainType.MaxDegreeOfFreedom
        self._join(
            lambda: self._client.moveToPositionAsync(
                x, y, z, p.speed_m_s, p.move_timeout_s, drivetrain, yaw, -1, 1, v
            ),
            p.move_timeout_s,
            what,
        )
        position, _ = self._read_state()
        off = float(np.linalg.norm(position - np.array([x, y, z])))
        if off > p.position_tolerance_m:
            raise LinkError(
                f"{self.name}: {what}: AirSim reports the vehicle {off:.2f} m from the target "
                f"(tolerance {p.position_tolerance_m:g} m)"
            )

    def _read_state(self) -> tuple[np.ndarray[Any, np.dtype[np.float64]], tuple[float, float, float, float]]:
        """Local NED position and body-to-NED quaternion (w, x, y, z) AirSim reports."""
        state = self._rpc(lambda: self._client.getMultirotorState(self.vehicle), "read the vehicle's state")
        k = state.kinematics_estimated
        position = np.array([k.position.x_val, k.position.y_val, k.position.z_val], dtype=np.float64)
        o = k.orientation
        orientation = (float(o.w_val), float(o.x_val), float(o.y_val), float(o.z_val))
        if not np.all(np.isfinite(position)):
            raise LinkError(f"{self.name}: AirSim reports no position for the vehicle")
        self._altitude_m = float(frames.local_ned_to_world(position, self.spawn_ned)[2])
        return position, orientation

    def _grab(self) -> tuple[np.ndarray[Any, np.dtype[np.uint8]], Any]:
        a, cam, v = self._airsim, self.params.camera_name, self.vehicle
        request = a.ImageRequest(cam, a.ImageType.Scene, False, False)
        responses = self._rpc(lambda: self._client.simGetImages([request], v), f"take a picture with {cam!r}")
        if len(responses) != 1:
            raise LinkError(f"{self.name}: AirSim answered {len(responses)} pictures to one request")
        r = responses[0]
        data = r.image_data_uint8
        raw = np.frombuffer(data if isinstance(data, (bytes, bytearray)) else bytes(data), dtype=np.uint8)
        h, w = int(r.height), int(r.width)
        if h <= 0 or w <= 0 or raw.size != h * w * 3:
            raise LinkError(
                f"{self.name}: AirSim sent {raw.size} bytes for a {w}x{h} picture from camera {cam!r} "
                f"(expected {w * h * 3}: is the camera's Scene capture on?)"
            )
        bgr = raw.reshape(h, w, 3)
        return np.ascontiguousarray(bgr[..., ::-1]), r
