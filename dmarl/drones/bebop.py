"""The Parrot Bebop 2 link, through pyparrot 1.5.20: the only module that imports pyparrot.

Body frame (ARSDK ``moveBy``, pyparrot ``move_relative(dx, dy, dz, dradians)``): dX forward,
dY right, dZ **down**, metres; dPsi the heading change, radians. The drone hovers with its
nose (and camera) toward the face it scans, so with ``cell_m`` the grid spacing:

    Left  (col - 1): (0, -cell_m, 0, 0)        Up   (row - 1): (0, 0, -cell_m, 0)
    Right (col + 1): (0, +cell_m, 0, 0)        Down (row + 1): (0, 0, +cell_m, 0)

The standoff (dX) and the heading never change during a mission.

How pyparrot is driven, and guarded:
- ``Bebop(drone_type="Bebop2", ip_address=...)`` does no networking; ``connect`` does a TCP
  handshake that can block with no time-out, so it runs in a thread with a deadline.
- pyparrot's waits (``move_relative``'s wait for moveByEnd, ``safe_takeoff``, ``safe_land``,
  ``set_max_altitude`` ...) loop on ``bebop.smart_sleep`` with no time-out of their own (or
  silently give up). This link replaces that ``smart_sleep`` on its Bebop object with one that
  raises LinkError once the current command's deadline has passed, so the real pyparrot code
  runs unmodified and still cannot hang.
- Every received frame passes a filter first: pyparrot's UDP listener hands the *last*
  datagram again after each 5 s receive time-out, which after lost contact could replay an
  old moveByEnd and end the next move early; a frame identical to a recent one (same buffer,
  sequence number and bytes) is acknowledged and dropped. The filter also times the last
  message heard, the link's "in contact" signal.
- Battery: pyparrot starts ``sensors.battery`` at 100; this link reports NaN until the drone
  has sent BatteryStateChanged.
- pyparrot has no take-picture method for the Bebop: pictures come from the video stream
  through ``DroneVision`` (ffmpeg). ``FrameSource`` is the seam: ``DroneVisionFrames`` for a
  real drone (needs ffmpeg; never run in this project's tests), ``CallableFrames`` for tests
  and emulated flights.
- The pose of a picture is the commanded viewpoint pose of the cell (no ground truth).

``connection`` swaps pyparrot's ``WifiConnection`` for a test double such as
``dmarl.drones.emulator.EmulatedConnection``. Imports: numpy, pyparrot (lazily, with a clear
LinkError when pyparrot or its undeclared dependency zeroconf is missing), dmarl.
"""

from __future__ import annotations

import collections
import ipaddress
import math
import shutil
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from dmarl.config import ACTIONS, CameraConfig, GridConfig, SafetyLimits
from dmarl.core.geometry import Pose
from dmarl.core.grid import Cell
from dmarl.drones.link import LinkStatus, Picture
from dmarl.drones.safety import geofence, run_with_deadline
from dmarl.errors import LinkError, SafetyViolation

U8 = npt.NDArray[np.uint8]

# Per action (0 Left, 1 Right, 2 Up, 3 Down): (forward, right, down) in cells; see above.
BODY_STEPS: tuple[tuple[float, float, float], ...] = (
    (0.0, -1.0, 0.0),
    (0.0, 1.0, 0.0),
    (0.0, 0.0, -1.0),
    (0.0, 0.0, 1.0),
)
AIRBORNE_STATES = (
    "takingoff",
    "hovering",
    "flying",
    "landing",
    "usertakeoff",
    "motor_ramping",
    "emergency_landing",
)
DEFAULT_IP = "192.168.42.1"
"""The Bebop 2's address on its own Wi-Fi network."""
_BATTERY = "BatteryStateChanged_battery_percent"
_ALTITUDE = "AltitudeChanged_altitude"
_MOVE_END = ("moveByEnd_dX", "moveByEnd_dY", "moveByEnd_dZ", "moveByEnd_dPsi", "moveByEnd_error")
# Ranges pyparrot accepts (it prints and ignores values outside them).
_MAX_ALTITUDE_RANGE, _MAX_DISTANCE_RANGE, _VERTICAL_SPEED_RANGE = (0.5, 150.0), (10.0, 2000.0), (0.5, 2.5)


def body_delta(action: int, cell_m: float) -> tuple[float, float, float, float]:
    """``move_relative`` arguments (dx forward, dy right, dz down, dradians) of one move."""
    f, r, d = BODY_STEPS[action]
    return (f * cell_m, r * cell_m, d * cell_m, 0.0)


@dataclass(frozen=True)
class BebopParams:
    connect_timeout_s: float = 15.0
    """TCP handshake with the drone, seconds."""
    connect_retries: int = 3
    """pyparrot's handshake retries."""
    reply_timeout_s: float = 5.0
    """Waiting for the drone's state after connecting, or for its reply to a setting, seconds."""
    takeoff_timeout_s: float = 20.0
    """Take-off until the drone hovers, seconds (the climb to the start cell is a move)."""
    move_timeout_s: float = 20.0
    """One relative move until moveByEnd, seconds."""
    land_timeout_s: float = 30.0
    """Landing until the drone reports landed, seconds."""
    frame_timeout_s: float = 5.0
    """Waiting for a fresh video frame, seconds."""
    contact_timeout_s: float = 2.0
    """No message from the drone for this long = contact lost, seconds."""
    move_tolerance_m: float = 0.1
    """Largest difference between a commanded and a reported displacement, metres."""
    climb_tolerance_m: float = 0.05
    """No climb after take-off when the start cell is this close to the hover altitude, metres."""


class ConnectionLayer(Protocol):
    """What an injected connection offers besides the ``WifiConnection`` methods pyparrot calls."""

    def attach(self, drone: Any) -> None:
        """Serve this pyparrot Bebop object."""

    def clock(self) -> float:
        """Monotonic seconds of the connection's time (an emulator's virtual clock)."""
        ...


class FrameSource(Protocol):
    """Where pictures come from."""

    def start(self, drone: Any) -> None:
        """Begin (the pyparrot Bebop object is passed for video-stream sources)."""

    def grab(self, pose: Pose, timeout_s: float) -> U8:
        """An RGB (H, W, 3) uint8 frame taken after the call began; ``pose`` is where the
        link believes the camera is (real sources ignore it)."""
        ...

    def stop(self) -> None: ...


class CallableFrames:
    """Frames from a function of the commanded pose (tests, emulated flights with a renderer)."""

    def __init__(self, fn: Callable[[Pose], U8]) -> None:
        self.fn = fn

    def start(self, drone: Any) -> None:
        pass

    def grab(self, pose: Pose, timeout_s: float) -> U8:
        return np.asarray(self.fn(pose))

    def stop(self) -> None:
        pass


class DroneVisionFrames:
    """Frames from the Bebop's video stream through pyparrot's DroneVision.

    DroneVision starts the stream, runs ``ffmpeg`` on pyparrot's ``bebop.sdp`` (RTP on UDP
    55004), which writes one PNG per frame into pyparrot's own ``images/`` folder (so the
    pyparrot install must be writable; DroneVision empties that folder on start), and reads
    them with OpenCV into a ring buffer. ``grab`` waits for ``settle_frames`` new frames, so
    the picture is taken after the move ended, returns it as RGB, and deletes PNGs already
    read (at 30 fps the folder would otherwise grow by gigabytes per flight).

    NOT RUN in this project: there is no ffmpeg and no drone here. Untested on hardware.
    """

    def __init__(self, settle_frames: int = 5, buffer_size: int = 30, open_timeout_s: float = 30.0) -> None:
        self.settle_frames, self.buffer_size, self.open_timeout_s = settle_frames, buffer_size, open_timeout_s
        self._vision: Any = None
        self._pruned = 1

    def start(self, drone: Any) -> None:
        if shutil.which("ffmpeg") is None:
            raise LinkError("the Bebop video stream needs the ffmpeg program on PATH; it was not found")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", SyntaxWarning)
                from pyparrot.DroneVision import DroneVision
        except ImportError as e:
            raise LinkError(f"pyparrot's DroneVision cannot be imported ({e}); it needs opencv") from None
        vision = DroneVision(drone, is_bebop=True, buffer_size=self.buffer_size, cleanup_old_images=True)
        opened = run_with_deadline(
            vision.open_video, self.open_timeout_s, "open the Bebop video stream", LinkError
        )
        if not opened:
            raise LinkError("ffmpeg could not open the Bebop video stream (see pyparrot's output above)")
        self._vision = vision

    def grab(self, pose: Pose, timeout_s: float) -> U8:
        vision = self._vision
        if vision is None:
            raise LinkError("the video stream is not open (FrameSource.start was not called)")
        wanted = int(vision.image_index) + self.settle_frames
        deadline = time.monotonic() + timeout_s
        while int(vision.image_index) < wanted:
            if time.monotonic() > deadline:
                raise LinkError(f"no new video frame from the Bebop within {timeout_s:g} s")
            time.sleep(0.01)
        frame = vision.get_latest_valid_picture()
        if frame is None:
            raise LinkError("the Bebop video buffer holds no valid frame")
        self._prune(int(vision.image_index) - 2 * self.buffer_size)
        return np.ascontiguousarray(np.asarray(frame, dtype=np.uint8)[..., ::-1])  # OpenCV's BGR -> RGB

    def _prune(self, below: int) -> None:
        folder = Path(self._vision.imagePath)
        for i in range(self._pruned, max(self._pruned, below)):
            (folder / f"image_{i:03d}.png").unlink(missing_ok=True)
        self._pruned = max(self._pruned, below)

    def stop(self) -> None:
        if self._vision is not None:
            vision, self._vision = self._vision, None
            vision.close_video()


def _import_bebop_class() -> Any:
    """pyparrot's Bebop class, or a LinkError saying what to install."""
    try:
        with warnings.catch_warnings():
            # pyparrot 1.5.20 compares strings with `is`; compiling it warns (an error under -W error).
            warnings.simplefilter("ignore", SyntaxWarning)
            from pyparrot.Bebop import Bebop
    except ImportError as e:
        missing = getattr(e, "name", None) or ""
        if missing.split(".")[0] == "zeroconf":
            raise LinkError("pyparrot 1.5.20 needs the zeroconf package, which it does not declare: "
                            "pip install zeroconf") from None  # fmt: skip
        if missing.split(".")[0] == "pyparrot":
            raise LinkError("the bebop link needs pyparrot: pip install pyparrot==1.5.20") from None
        raise LinkError(f"pyparrot cannot be imported: {e}") from None
    return Bebop


class BebopLink:
    """One Parrot Bebop 2 flying the grid of ``face`` (implements ``DroneLink``).

    ``poses`` maps each cell to its commanded viewpoint pose (world z = altitude above the
    take-off point: place the drone on the ground below its start cell, nose to the face).
    ``status().cell`` is (-1, -1) before take-off and after landing. Wrap it in
    ``dmarl.drones.safety.SafeLink`` before flying.
    """

    kind = "bebop"

    def __init__(
        self,
        name: str,
        face: str,
        grid: GridConfig,
        camera: CameraConfig,
        poses: Callable[[Cell], Pose] | Mapping[Cell, Pose],
        ip_address: str = DEFAULT_IP,
        connection: ConnectionLayer | None = None,
        frames: FrameSource | None = None,
        params: BebopParams | None = None,
    ) -> None:
        self.name, self.face, self.grid, self.camera = name, face, grid, camera
        self.params = params if params is not None else BebopParams()
        try:
            self.ip_address = ipaddress.IPv4Address(ip_address).exploded
        except ValueError:
            raise LinkError(f"{name}: ip_address {ip_address!r} is not an IPv4 address") from None
        self._poses = poses
        self._frames: FrameSource = frames if frames is not None else DroneVisionFrames()
        # The literal "Bebop2" matters: WifiConnection tests drone_type with `is`.
        self._bebop: Any = _import_bebop_class()(drone_type="Bebop2", ip_address=self.ip_address)
        self._clock: Callable[[], float] = time.monotonic
        if connection is not None:
            connection.attach(self._bebop)
            self._bebop.drone_connection = connection
            self._clock = connection.clock
        self._local = threading.local()
        self._lock = threading.Lock()
        self._recent: collections.deque[tuple[int, int, bytes]] = collections.deque(maxlen=32)
        self._heard_at = -math.inf
        self._connected = False
        self._frames_started = False
        self._cell: Cell | None = None
        self._install_guards()

    # ------------------------------------------------------------------ DroneLink

    def connect(self) -> None:
        if self._connected:
            return
        p = self.params
        try:
            ok = run_with_deadline(
                lambda: self._bebop.connect(p.connect_retries), p.connect_timeout_s,
                f"{self.name}: connect to the Bebop at {self.ip_address}", LinkError,
            )  # fmt: skip
        except OSError as e:  # pyparrot's TCP handshake raises the socket's error as it is
            raise LinkError(
                f"{self.name}: no Bebop 2 answered at {self.ip_address} ({e.strerror or e}): "
                "is the drone on, and this machine on its Wi-Fi?"
            ) from None
        if not ok:
            raise LinkError(
                f"{self.name}: no Bebop 2 answered at {self.ip_address} "
                "(TCP handshake on port 44444 failed); is this machine on the drone's Wi-Fi?"
            )
        self._connected = True
        self._heard_at = self._clock()
        try:
            sensors = self._bebop.sensors
            with self._deadline(p.reply_timeout_s, "reading the drone's state after connecting"):
                self._bebop.ask_for_state_update()
                while _BATTERY not in sensors.sensors_dict or sensors.flying_state == "unknown":
                    self._bebop.smart_sleep(0.1)
            self._point_camera()
            self._frames.start(self._bebop)
            self._frames_started = True
        except BaseException:
            self._disconnect()
            raise

    def apply_limits(self, limits: SafetyLimits) -> None:
        """Set the drone's own limits: max altitude, geofence radius (enabled), autonomous speeds."""
        self._need_connected("set limits")
        _in_range("max_altitude_m", limits.max_altitude_m, _MAX_ALTITUDE_RANGE, self.name)
        _in_range("max_distance_m", limits.max_distance_m, _MAX_DISTANCE_RANGE, self.name)
        _in_range("max_vertical_speed_m_s", limits.max_vertical_speed_m_s, _VERTICAL_SPEED_RANGE, self.name)
        b, t = self._bebop, self.params.reply_timeout_s
        with self._deadline(t, "setting the max altitude"):
            b.sensors.max_altitude_changed = False  # pyparrot never clears it
            b.set_max_altitude(limits.max_altitude_m)
        self._confirm("MaxAltitudeChanged_current", limits.max_altitude_m, "max altitude")
        with self._deadline(t, "setting the max distance"):
            b.set_max_distance(limits.max_distance_m)
        self._confirm("MaxDistanceChanged_current", limits.max_distance_m, "max distance")
        with self._deadline(t, "enabling the geofence"):
            # pyparrot 1.5.20 waits on an attribute its sensors never initialise.
            b.sensors.no_fly_over_max_distance_changed = False
            b.enable_geofence(1)
        self._confirm("NoFlyOverMaxDistanceChanged_shouldNotFlyOver", 1, "geofence")
        self._set_float("setAutonomousFlightMaxHorizontalSpeed", limits.max_speed_m_s,
                        "AutonomousFlightMaxHorizontalSpeed_value")  # fmt: skip
        self._set_float("setAutonomousFlightMaxVerticalSpeed", limits.max_vertical_speed_m_s,
                        "AutonomousFlightMaxVerticalSpeed_value")  # fmt: skip

    def takeoff(self, start: Cell) -> None:
        self._need_connected("take off")
        if self.flying_state != "landed":
            raise LinkError(
                f"{self.name}: cannot take off, the drone reports {self.flying_state!r}, not 'landed'"
            )
        if not 0 <= start[0] < self.grid.rows or not 0 <= start[1] < self.grid.cols:
            raise SafetyViolation(
                f"{self.name}: start cell {start} is outside the {self.grid.rows}x{self.grid.cols} grid"
            )
        target_m = self.cell_altitude_m(start)
        p = self.params
        with self._deadline(p.takeoff_timeout_s, "take-off"):
            self._bebop.safe_takeoff(p.takeoff_timeout_s)
        if self.flying_state not in ("hovering", "flying"):
            raise LinkError(
                f"{self.name}: take-off did not complete, the drone reports {self.flying_state!r}"
            )
        hover_m = self.measured_altitude_m()
        if hover_m is None:
            raise LinkError(f"{self.name}: the drone reported no altitude after take-off")
        if abs(target_m - hover_m) > p.climb_tolerance_m:
            self._move_relative(
                (0.0, 0.0, -(target_m - hover_m), 0.0), f"climb to the start cell {start} ({target_m:.2f} m)"
            )
        self._cell = start

    def move(self, action: int) -> Cell:
        self._need_connected("move")
        if self._cell is None:
            raise LinkError(f"{self.name}: move before take-off")
        target = geofence(self.grid, self._cell, action, self.name)
        if self.flying_state not in ("hovering", "flying"):
            raise LinkError(f"{self.name}: cannot move, the drone reports {self.flying_state!r}")
        self._move_relative(
            body_delta(int(action), self.grid.cell_m), f"move {ACTIONS[int(action)]} to cell {target}"
        )
        self._cell = target
        return target

    def capture(self, rng: np.random.Generator) -> Picture:
        """A frame at the current cell with its commanded pose (``rng`` is unused: a real
        picture has no simulated variant)."""
        self._need_connected("capture")
        if self._cell is None:
            raise LinkError(f"{self.name}: capture before take-off")
        pose = self._pose(self._cell)
        image = self._frames.grab(pose, self.params.frame_timeout_s)
        want = (self.camera.height, self.camera.width, 3)
        if image.dtype != np.uint8 or image.shape != want:
            raise LinkError(
                f"{self.name}: frame is {image.dtype} {image.shape}, the camera config says uint8 {want}: "
                "set camera.width/height and the intrinsics to the video stream's"
            )
        return Picture(image=image, pose=pose, variant=0)

    def land(self) -> None:
        """Land and wait until landed. If that fails, send Landing once more on the
        high-priority channel (pyparrot's emergency_land; motors are not cut) and raise."""
        if not self._connected or self.flying_state == "landed":
            self._cell = None
            return
        p = self.params
        try:
            with self._deadline(p.land_timeout_s, "landing"):
                self._bebop.safe_land(p.land_timeout_s)
            if self.flying_state != "landed":
                raise LinkError(
                    f"{self.name}: landing did not complete, the drone reports {self.flying_state!r}"
                )
        except LinkError:
            self._bebop.emergency_land()
            raise
        self._cell = None

    def status(self) -> LinkStatus:
        return LinkStatus(
            connected=self._in_contact(),
            flying=self.flying_state in AIRBORNE_STATES,
            battery_pct=self.battery_pct(),
            cell=self._cell if self._cell is not None else (-1, -1),
        )

    def close(self) -> None:
        """Stop the video, land if still flying, disconnect (pyparrot's listener thread is not a
        daemon: a process that skips this never exits)."""
        try:
            if self._frames_started:
                self._frames_started = False
                self._frames.stop()
            if self._connected and self.flying_state in AIRBORNE_STATES:
                self.land()
        finally:
            self._disconnect()

    # ------------------------------------------------------------------ extras

    @property
    def drone(self) -> Any:
        """The pyparrot ``Bebop`` object."""
        return self._bebop

    @property
    def flying_state(self) -> str:
        """The drone's last reported flying state (pyparrot's name; 'unknown' before any)."""
        return str(self._bebop.sensors.flying_state)

    def battery_pct(self) -> float:
        value = self._bebop.sensors.sensors_dict.get(_BATTERY)
        return float(value) if value is not None else math.nan

    def cell_altitude_m(self, cell: Cell) -> float:
        """Altitude of a cell's viewpoint above the take-off point (world z)."""
        return float(self._pose(cell).translation[2])

    def measured_altitude_m(self) -> float | None:
        value = self._bebop.sensors.sensors_dict.get(_ALTITUDE)
        return float(value) if value is not None else None

    # ------------------------------------------------------------------ internals

    def _pose(self, cell: Cell) -> Pose:
        try:
            return self._poses[cell] if isinstance(self._poses, Mapping) else self._poses(cell)
        except KeyError:
            raise LinkError(f"{self.name}: no viewpoint pose for cell {cell}") from None

    def _need_connected(self, doing: str) -> None:
        if not self._connected:
            raise LinkError(f"{self.name}: not connected; connect() before trying to {doing}")

    def _in_contact(self) -> bool:
        now = self._clock()
        with self._lock:
            heard = self._heard_at
        return self._connected and now - heard <= self.params.contact_timeout_s

    def _disconnect(self) -> None:
        if self._connected:
            self._connected = False
            self._bebop.disconnect()

    def _install_guards(self) -> None:
        """Wrap the Bebop object's smart_sleep (deadlines) and update_sensors (stale frames)."""
        bebop = self._bebop
        sleep, update = bebop.smart_sleep, bebop.update_sensors

        def smart_sleep(timeout: float) -> None:
            deadline = getattr(self._local, "deadline", None)
            now = self._clock()  # never inside self._lock: an emulator's clock takes its own lock
            if deadline is not None and now >= deadline[0]:
                _, what, seconds = deadline
                with self._lock:
                    silent = now - self._heard_at
                raise LinkError(
                    f"{self.name}: {what} did not finish within {seconds:g} s "
                    f"(last message from the drone {silent:.1f} s ago)"
                )
            sleep(timeout)

        def update_sensors(
            data_type: int, buffer_id: int, sequence_number: int, raw_data: bytes, ack: bool
        ) -> None:
            key = (int(buffer_id), int(sequence_number), bytes(raw_data))
            now = self._clock()
            with self._lock:
                stale = key in self._recent
                if not stale:
                    self._recent.append(key)
                    self._heard_at = now
            if not stale:
                update(data_type, buffer_id, sequence_number, raw_data, ack)
            elif ack:
                bebop.drone_connection.ack_packet(buffer_id, sequence_number)

        bebop.smart_sleep = smart_sleep
        bebop.update_sensors = update_sensors

    @contextmanager
    def _deadline(self, seconds: float, what: str) -> Iterator[None]:
        """pyparrot waits inside this block raise LinkError after ``seconds`` (this thread only)."""
        previous = getattr(self._local, "deadline", None)
        self._local.deadline = (self._clock() + seconds, what, seconds)
        try:
            yield
        finally:
            self._local.deadline = previous

    def _move_relative(self, delta: tuple[float, float, float, float], what: str) -> None:
        sensors = self._bebop.sensors
        for key in _MOVE_END:
            sensors.sensors_dict.pop(key, None)
        with self._deadline(self.params.move_timeout_s, what):
            self._bebop.move_relative(*delta)
            while _MOVE_END[-1] not in sensors.sensors_dict:  # all of moveByEnd parsed
                self._bebop.smart_sleep(0.01)
        done = tuple(float(sensors.sensors_dict.get(k, math.nan)) for k in _MOVE_END[:3])
        error = sensors.sensors_dict[_MOVE_END[-1]]
        moved = ", ".join(f"{n}={v:+.2f}" for n, v in zip(("dX", "dY", "dZ"), done, strict=True))
        if error != "ok":
            raise LinkError(f"{self.name}: {what}: the drone ended the move with error {error!r} ({moved} m)")
        if any(abs(d - a) > self.params.move_tolerance_m for d, a in zip(done, delta[:3], strict=True)):
            asked = ", ".join(f"{n}={v:+.2f}" for n, v in zip(("dX", "dY", "dZ"), delta[:3], strict=True))
            raise LinkError(f"{self.name}: {what}: asked {asked} m, the drone reports {moved} m")

    def _point_camera(self) -> None:
        """Tilt the camera down by camera.tilt_deg and wait until the drone reports it there."""
        tilt = -float(self.camera.tilt_deg)  # ARSDK: negative tilt looks down
        reported = self._bebop.sensors.sensors_dict
        with self._deadline(self.params.reply_timeout_s, f"tilting the camera to {tilt:g} degrees"):
            self._bebop.pan_tilt_camera(tilt, 0.0)
            while abs(float(reported.get("OrientationV2_tilt", math.inf)) - tilt) > 1.0:
                self._bebop.smart_sleep(0.1)

    def _set_float(self, command: str, value: float, reply: str) -> None:
        b = self._bebop
        b.sensors.sensors_dict.pop(reply, None)
        command_tuple = b.command_parser.get_command_tuple("ardrone3", "PilotingSettings", command)
        with self._deadline(self.params.reply_timeout_s, f"{command}({value:g})"):
            b.drone_connection.send_param_command_packet(
                command_tuple, param_tuple=[value], param_type_tuple=["float"]
            )
            while reply not in b.sensors.sensors_dict:
                b.smart_sleep(0.1)
        self._confirm(reply, value, command)

    def _confirm(self, key: str, wanted: float, what: str, tolerance: float | None = None) -> None:
        """The drone's reply ``key`` must equal ``wanted`` (float32 precision unless ``tolerance``)."""
        got = self._bebop.sensors.sensors_dict.get(key)
        tol = tolerance if tolerance is not None else 1e-5 * max(1.0, abs(wanted))
        if got is None or abs(float(got) - wanted) > tol:
            raise LinkError(f"{self.name}: asked the drone for {what} {wanted:g}, it reports {got!r}")


def _in_range(key: str, value: float, bounds: tuple[float, float], who: str) -> None:
    if not bounds[0] <= value <= bounds[1]:
        raise SafetyViolation(
            f"{who}: safety.{key} = {value:g} is outside the Bebop 2's range {bounds[0]:g}-{bounds[1]:g}"
        )
