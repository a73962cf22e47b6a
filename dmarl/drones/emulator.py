"""An emulated Parrot Bebop 2 behind pyparrot's connection layer (a test double, no network).

pyparrot's ``Bebop`` sends every command through ``bebop.drone_connection`` (a
``WifiConnection``: ``send_noparam_command_packet_ack``, ``send_param_command_packet``,
``send_single_pcmd_command``, ...) and learns the drone's state only from the ARSDK frames it
receives, which ``Bebop.update_sensors`` parses with pyparrot's ``DroneSensorParser`` into
``bebop.sensors``. ``EmulatedConnection`` takes the place of ``drone_connection``:

- it decodes each command tuple ``(project, class, command)`` and its parameters with the
  ARSDK XML dictionaries that pyparrot ships beside its ``DroneCommandParser`` (so the names
  are pyparrot's own), checks the parameter types against the XML and round-trips them
  through their wire encoding (a float travels as float32), and records every command;
- it keeps an emulated drone: flying state, position in its take-off frame, heading,
  battery, on-board settings;
- it answers with the frames the drone sends (FlyingStateChanged takingoff -> hovering,
  moveByEnd after a relative move, AltitudeChanged and BatteryStateChanged telemetry, the
  ``...Changed`` reply to each setting), encoded as on the wire and handed to the real
  ``Bebop.update_sensors``. Everything above the connection (Bebop's methods and
  busy-waits, the sensor parser) runs unmodified.

Time is virtual: ``smart_sleep(t)`` (which pyparrot calls in all its waits) advances the
emulator's clock by ``t`` and delivers what falls due; nothing sleeps and no socket opens.
An ack'd send takes 0.5 s of virtual time, as ``WifiConnection.send_command_packet_ack``
does. Faults can be injected: lost contact, moves that never end, a refused take-off.
Like pyparrot's UDP listener (``_listen_socket``), after 5 s without any datagram the
connection hands the last one to the drone object again.

Imports: the standard library only. pyparrot itself is reached through the ``Bebop``
object the connection is attached to (its parser's XML files, its ``update_sensors``).
"""

from __future__ import annotations

import heapq
import inspect
import math
import struct
import threading
import xml.etree.ElementTree as ET
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dmarl.errors import LinkError

Value = float | int | str

# ARSDK wire encoding of each XML argument type (little-endian; enums are 32-bit).
_FORMATS: dict[str, str] = {
    "u8": "<B", "i8": "<b", "u16": "<H", "i16": "<h", "u32": "<I", "i32": "<i",
    "u64": "<Q", "i64": "<q", "float": "<f", "double": "<d", "enum": "<i",
}  # fmt: skip
# pyparrot's WifiConnection framing: data types and the drone-to-controller buffers.
DATA_NO_ACK, DATA_WITH_ACK = 2, 4
BUFFER_NO_ACK, BUFFER_ACK = 126, 127
ACK_SEND_S = 0.5
"""Virtual seconds an ack'd send takes (WifiConnection sleeps 0.5 s waiting for the ack)."""
STALE_REPLAY_S = 5.0
"""pyparrot's UDP receive timeout; on timeout its listener re-handles the last datagram."""
AIRBORNE = ("takingoff", "hovering", "flying")


@dataclass(frozen=True)
class ArgSpec:
    name: str
    type: str
    """ARSDK type: u8 ... double, enum, string."""
    enum: tuple[str, ...] = ()


@dataclass(frozen=True)
class CommandSpec:
    project: str
    klass: str
    name: str
    ids: tuple[int, int, int]
    args: tuple[ArgSpec, ...]
    no_ack: bool
    """Sent by the drone on its non-ack buffer (XML ``buffer="NON_ACK"``)."""


class ArsdkDictionary:
    """ARSDK commands and events by ids and by name, read from pyparrot's XML files."""

    def __init__(self, xml_paths: Sequence[Path]) -> None:
        self.by_ids: dict[tuple[int, int, int], CommandSpec] = {}
        self.by_name: dict[tuple[str, str, str], CommandSpec] = {}
        for path in xml_paths:
            project = ET.parse(path).getroot()
            if project.tag != "project":
                raise LinkError(
                    f"{path} is not an ARSDK dictionary: root <{project.tag}>, expected <project>"
                )
            pid = int(project.attrib["id"])
            for klass in project.iter("myclass"):
                cid = int(klass.attrib["id"])
                for cmd in klass.iter("cmd"):
                    args = tuple(
                        ArgSpec(
                            a.attrib["name"],
                            a.attrib["type"],
                            tuple(e.attrib["name"] for e in a.iter("enum")),
                        )
                        for a in cmd.iter("arg")
                    )
                    spec = CommandSpec(
                        project.attrib["name"], klass.attrib["name"], cmd.attrib["name"],
                        (pid, cid, int(cmd.attrib["id"])), args, cmd.attrib.get("buffer") == "NON_ACK",
                    )  # fmt: skip
                    self.by_ids[spec.ids] = spec
                    self.by_name[(spec.project, spec.klass, spec.name)] = spec

    @classmethod
    def of_pyparrot(cls, drone: Any) -> ArsdkDictionary:
        """The dictionary pyparrot's own parser reads (common.xml and ardrone3.xml beside it)."""
        folder = Path(inspect.getfile(type(drone.command_parser))).parent
        return cls([folder / "common.xml", folder / "ardrone3.xml"])

    def spec(self, project: str, klass: str, name: str) -> CommandSpec:
        try:
            return self.by_name[(project, klass, name)]
        except KeyError:
            raise LinkError(f"no ARSDK command {project}.{klass}.{name} in pyparrot's XML") from None

    def encode(self, spec: CommandSpec, values: Sequence[Value]) -> bytes:
        """The frame payload (4-byte command header, then the arguments) of a command."""
        if len(values) != len(spec.args):
            raise LinkError(f"{spec.name} takes {len(spec.args)} arguments, got {len(values)}")
        out = struct.pack("<BBH", *spec.ids)
        for arg, v in zip(spec.args, values, strict=True):
            out += _pack(arg, v)
        return out


def _pack(arg: ArgSpec, value: Value) -> bytes:
    if arg.type == "string":
        return str(value).encode() + b"\0"
    if arg.type == "enum" and isinstance(value, str):
        value = arg.enum.index(value)
    return struct.pack(_FORMATS[arg.type], value)


def _wire(arg: ArgSpec, value: Value) -> Value:
    """The value as the drone decodes it (float32 rounding, enum index -> name)."""
    if arg.type == "string":
        return str(value)
    (decoded,) = struct.unpack(_FORMATS[arg.type], _pack(arg, value))
    if arg.type == "enum":
        return arg.enum[decoded] if 0 <= decoded < len(arg.enum) else int(decoded)
    return float(decoded) if arg.type in ("float", "double") else int(decoded)


@dataclass(frozen=True)
class SentCommand:
    t_s: float
    """Virtual time the command was sent, seconds."""
    project: str
    klass: str
    name: str
    args: dict[str, Value]
    """Arguments as the drone decodes them (floats as float32, enums by name)."""
    channel: str
    """'ack', 'no_ack' or 'high_priority'."""
    delivered: bool
    """False when the drone never heard it (lost contact)."""


@dataclass
class Faults:
    """Faults to inject; flip them at any time, they act from then on."""

    lost_contact: bool = False
    """Nothing reaches the drone and nothing comes back (the drone keeps flying its own way)."""
    hang_moves: bool = False
    """moveBy is accepted but never ends: no moveByEnd is ever sent."""
    refuse_takeoff: bool = False
    """TakeOff is acknowledged and ignored."""


@dataclass
class _Segment:
    """Straight-line motion in the take-off frame (x forward, y right, z down)."""

    t0: float
    t1: float
    p0: tuple[float, float, float]
    p1: tuple[float, float, float]

    def at(self, t: float) -> tuple[float, float, float]:
        u = 1.0 if self.t1 <= self.t0 else min(1.0, max(0.0, (t - self.t0) / (self.t1 - self.t0)))
        return (
            self.p0[0] + u * (self.p1[0] - self.p0[0]),
            self.p0[1] + u * (self.p1[1] - self.p0[1]),
            self.p0[2] + u * (self.p1[2] - self.p0[2]),
        )


@dataclass
class _Move:
    generation: int
    start: tuple[float, float, float]
    dpsi: float


# Setting command -> (its state event, the range the drone reports), ARSDK names.
_SETTINGS: dict[tuple[str, str], tuple[str, str, tuple[float, float] | None]] = {
    ("PilotingSettings", "MaxAltitude"): ("PilotingSettingsState", "MaxAltitudeChanged", (0.5, 150.0)),
    ("PilotingSettings", "MaxTilt"): ("PilotingSettingsState", "MaxTiltChanged", (5.0, 30.0)),
    ("PilotingSettings", "MaxDistance"): ("PilotingSettingsState", "MaxDistanceChanged", (10.0, 2000.0)),
    ("PilotingSettings", "NoFlyOverMaxDistance"):
        ("PilotingSettingsState", "NoFlyOverMaxDistanceChanged", None),
    ("PilotingSettings", "setAutonomousFlightMaxHorizontalSpeed"):
        ("PilotingSettingsState", "AutonomousFlightMaxHorizontalSpeed", None),
    ("PilotingSettings", "setAutonomousFlightMaxVerticalSpeed"):
        ("PilotingSettingsState", "AutonomousFlightMaxVerticalSpeed", None),
    ("SpeedSettings", "MaxVerticalSpeed"): ("SpeedSettingsState", "MaxVerticalSpeedChanged", (0.5, 2.5)),
    ("SpeedSettings", "MaxRotationSpeed"): ("SpeedSettingsState", "MaxRotationSpeedChanged", (10.0, 200.0)),
    ("Camera", "OrientationV2"): ("CameraState", "OrientationV2", None),
}  # fmt: skip


class EmulatedConnection:
    """Stands in for pyparrot's ``WifiConnection``; see the module docstring.

    Attach it to a pyparrot ``Bebop`` (``attach``; ``BebopLink`` does this when given one as
    ``connection``). Inspect ``commands`` (what pyparrot sent), ``events`` (what the drone
    answered), ``flying_state``, ``body_position_m()`` and ``battery_pct``.
    """

    def __init__(
        self,
        battery_pct: float = 100.0,
        takeoff_altitude_m: float = 1.0,
        takeoff_s: float = 2.5,
        horizontal_speed_m_s: float = 1.0,
        vertical_speed_m_s: float = 0.5,
        latency_s: float = 0.02,
        telemetry_period_s: float = 0.2,
        drain_pct_per_s: float = 0.07,
        faults: Faults | None = None,
    ) -> None:
        if telemetry_period_s <= 0 or takeoff_s <= 0 or latency_s < 0:
            raise LinkError("emulated Bebop: telemetry_period_s and takeoff_s must be > 0, latency_s >= 0")
        self.faults = faults if faults is not None else Faults()
        self.battery_pct = float(battery_pct)
        self.takeoff_altitude_m, self.takeoff_s, self.latency_s = takeoff_altitude_m, takeoff_s, latency_s
        self.telemetry_period_s, self.drain_pct_per_s = telemetry_period_s, drain_pct_per_s
        self.settings: dict[str, float] = {
            "max_altitude_m": 150.0,
            "horizontal_speed_m_s": horizontal_speed_m_s,
            "vertical_speed_m_s": vertical_speed_m_s,
        }
        self.commands: list[SentCommand] = []
        self.events: list[tuple[float, str, tuple[Value, ...]]] = []
        self.acks_from_controller: list[tuple[int, int]] = []
        self.flying_state = "landed"
        self.is_connected = False
        self._lock = threading.RLock()
        self._t = 0.0
        self._queue: list[tuple[float, int, Callable[[], None]]] = []
        self._order = 0
        self._seg = _Segment(0.0, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        self._psi = 0.0
        self._move: _Move | None = None
        self._generation = 0
        self._seq = {BUFFER_NO_ACK: 0, BUFFER_ACK: 0}
        self._last_frame: tuple[int, int, int, bytes] | None = None
        self._last_rx_t = 0.0
        self._next_tick = 0.0
        self._drone: Any = None
        self._dict: ArsdkDictionary | None = None

    # ------------------------------------------------------------------ set-up and inspection

    def attach(self, drone: Any) -> None:
        """Serve this pyparrot drone object (and read the ARSDK XML its parser uses)."""
        self._drone = drone
        self._dict = ArsdkDictionary.of_pyparrot(drone)

    def clock(self) -> float:
        """The emulator's virtual time, seconds."""
        with self._lock:
            return self._t

    def advance(self, seconds: float) -> None:
        """Let virtual time pass (the drone flies on, telemetry flows)."""
        with self._lock:
            self._advance(self._t + max(0.0, seconds))

    def body_position_m(self) -> tuple[float, float, float]:
        """(forward, right, altitude) of the drone in its take-off frame, metres."""
        with self._lock:
            x, y, z = self._seg.at(self._t)
            return (x, y, -z)

    def set_battery(self, pct: float) -> None:
        """Set the charge and let the drone report it."""
        with self._lock:
            self.battery_pct = float(pct)
            self._emit("common", "CommonState", "BatteryStateChanged", int(self.battery_pct))

    def emit(self, project: str, klass: str, name: str, *values: Value) -> None:
        """Send one event frame now, as the drone would (for tests of odd drone behaviour)."""
        with self._lock:
            self._emit(project, klass, name, *values)

    def replay_last_frame(self) -> None:
        """Hand the last frame to the drone object again (what pyparrot's listener does after
        a receive timeout): same buffer, same sequence number, same bytes."""
        with self._lock:
            if self._last_frame is not None:
                self._deliver(*self._last_frame)

    def sent(self, name: str) -> list[SentCommand]:
        """The commands of one name that pyparrot sent, in order."""
        return [c for c in self.commands if c.name == name]

    # ------------------------------------------------------------------ WifiConnection interface

    def connect(self, num_retries: int) -> bool:
        with self._lock:
            if self.faults.lost_contact:
                return False
            self.is_connected = True
            self._last_rx_t = self._next_tick = self._t
            return True

    def disconnect(self) -> None:
        with self._lock:
            self.is_connected = False

    def smart_sleep(self, timeout: float) -> None:
        self.advance(timeout)

    def ack_packet(self, buffer_id: int, packet_id: int) -> None:
        with self._lock:
            self.acks_from_controller.append((buffer_id, packet_id))

    def send_noparam_command_packet_ack(self, command_tuple: Sequence[int]) -> bool:
        return self._send(command_tuple, (), None, "ack")

    def send_noparam_high_priority_command_packet(self, command_tuple: Sequence[int]) -> None:
        self._send(command_tuple, (), None, "high_priority")

    def send_param_command_packet(
        self, command_tuple: Sequence[int], param_tuple: Sequence[Value] | None = None,
        param_type_tuple: Sequence[str] | int = 0, ack: bool = True,
    ) -> bool | None:  # fmt: skip
        types = list(param_type_tuple) if not isinstance(param_type_tuple, int) else None
        sent = self._send(command_tuple, tuple(param_tuple or ()), types, "ack" if ack else "no_ack")
        return sent if ack else None

    def send_enum_command_packet_ack(
        self, command_tuple: Sequence[int], enum_value: int, usb_id: int | None = None
    ) -> bool:
        values: tuple[Value, ...] = (enum_value,) if usb_id is None else (usb_id, enum_value)
        return self._send(command_tuple, values, None, "ack")

    def send_single_pcmd_command(
        self, command_tuple: Sequence[int], roll: float, pitch: float, yaw: float, vertical_movement: float
    ) -> None:
        values = (1, int(roll), int(pitch), int(yaw), int(vertical_movement), 0)
        self._send(command_tuple, values, None, "no_ack")

    def send_pcmd_command(
        self, command_tuple: Sequence[int], roll: float, pitch: float, yaw: float,
        vertical_movement: float, duration: float,
    ) -> None:  # fmt: skip
        end = self.clock() + duration
        while self.clock() < end:
            self.send_single_pcmd_command(command_tuple, roll, pitch, yaw, vertical_movement)
            self.smart_sleep(0.1)

    def send_turn_command(self, command_tuple: Sequence[int], degrees: int) -> bool:
        return self._send(command_tuple, (degrees,), None, "ack")

    def send_camera_move_command(self, command_tuple: Sequence[int], pan: float, tilt: float) -> None:
        self._send(command_tuple, (pan, tilt), None, "ack")

    def send_fly_relative_command(
        self,
        command_tuple: Sequence[int],
        change_x: float,
        change_y: float,
        change_z: float,
        change_angle: float,
    ) -> None:
        self._send(command_tuple, (change_x, change_y, change_z, change_angle), None, "ack")

    # ------------------------------------------------------------------ the drone's side

    def _arsdk(self) -> ArsdkDictionary:
        if self._dict is None:
            raise LinkError("emulated Bebop: attach(drone) was not called before the first command")
        return self._dict

    def _send(
        self, ids: Sequence[int], values: tuple[Value, ...], types: list[str] | None, channel: str
    ) -> bool:
        with self._lock:
            key = (int(ids[0]), int(ids[1]), int(ids[2]))
            spec = self._arsdk().by_ids.get(key)
            if spec is None:
                raise LinkError(
                    f"emulated Bebop: pyparrot sent command ids {key}, which no ARSDK XML defines"
                )
            if len(values) != len(spec.args):
                raise LinkError(
                    f"emulated Bebop: {spec.name} sent with {len(values)} parameters, "
                    f"the XML has {len(spec.args)}"
                )
            for arg, declared in zip(spec.args, types or (), strict=False):
                if declared != arg.type:
                    raise LinkError(
                        f"emulated Bebop: {spec.name}.{arg.name} sent as {declared!r}, "
                        f"the XML says {arg.type!r}"
                    )
            args = {a.name: _wire(a, v) for a, v in zip(spec.args, values, strict=True)}
            heard = self.is_connected and not self.faults.lost_contact
            self.commands.append(
                SentCommand(self._t, spec.project, spec.klass, spec.name, args, channel, heard)
            )
            if heard:
                self._schedule(self.latency_s, lambda: self._handle(spec, args))
            if channel == "ack":
                self._advance(self._t + ACK_SEND_S)
            return heard

    def _handle(self, spec: CommandSpec, args: dict[str, Value]) -> None:
        key = (spec.klass, spec.name)
        if spec.project == "common" and key == ("Common", "AllStates"):
            self._all_states()
        elif spec.project != "ardrone3":
            return
        elif key == ("Piloting", "TakeOff"):
            self._takeoff()
        elif key == ("Piloting", "Landing"):
            self._land()
        elif key == ("Piloting", "Emergency"):
            self._stop_move()
            self._seg = _Segment(self._t, self._t, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
            self._set_state("emergency")
        elif key == ("Piloting", "moveBy"):
            self._move_by(*(float(args[k]) for k in ("dX", "dY", "dZ", "dPsi")))
        elif key == ("Piloting", "FlatTrim"):
            self._emit("ardrone3", "PilotingState", "FlatTrimChanged")
        elif key == ("MediaStreaming", "VideoEnable"):
            self._emit(
                "ardrone3",
                "MediaStreamingState",
                "VideoEnableChanged",
                "enabled" if args["enable"] else "disabled",
            )
        elif key in _SETTINGS:
            self._setting(spec, args)

    def _setting(self, spec: CommandSpec, args: dict[str, Value]) -> None:
        state_class, event, bounds = _SETTINGS[(spec.klass, spec.name)]
        values: list[Value] = list(args.values())
        if bounds is not None:
            values = [min(max(float(values[0]), bounds[0]), bounds[1]), bounds[0], bounds[1]]
        name = spec.name
        if name == "MaxAltitude":
            self.settings["max_altitude_m"] = float(values[0])
        elif name == "setAutonomousFlightMaxHorizontalSpeed":
            self.settings["horizontal_speed_m_s"] = float(values[0])
        elif name == "setAutonomousFlightMaxVerticalSpeed":
            self.settings["vertical_speed_m_s"] = float(values[0])
        self._emit("ardrone3", state_class, event, *values)

    def _all_states(self) -> None:
        self._emit("common", "CommonState", "BatteryStateChanged", int(self.battery_pct))
        self._emit("ardrone3", "PilotingState", "FlyingStateChanged", self.flying_state)
        self._emit("ardrone3", "PilotingState", "AltitudeChanged", self._altitude())
        self._emit("common", "CommonState", "AllStatesChanged")

    def _set_state(self, state: str) -> None:
        if state != self.flying_state:
            self.flying_state = state
            self._emit("ardrone3", "PilotingState", "FlyingStateChanged", state)

    def _takeoff(self) -> None:
        if self.flying_state != "landed" or self.faults.refuse_takeoff:
            return
        self._set_state("takingoff")
        self._seg = _Segment(
            self._t, self._t + self.takeoff_s, self._pos(), (*self._pos()[:2], -self.takeoff_altitude_m)
        )
        self._schedule(
            self.takeoff_s, lambda: self._set_state("hovering") if self.flying_state == "takingoff" else None
        )

    def _land(self) -> None:
        if self.flying_state not in AIRBORNE:
            return
        self._stop_move()
        p = self._pos()
        duration = 0.5 + abs(p[2]) / 0.5
        self._seg = _Segment(self._t, self._t + duration, p, (p[0], p[1], 0.0))
        self._set_state("landing")
        self._schedule(
            duration, lambda: self._set_state("landed") if self.flying_state == "landing" else None
        )

    def _move_by(self, dx: float, dy: float, dz: float, dpsi: float) -> None:
        if self.flying_state not in ("hovering", "flying"):
            self._emit("ardrone3", "PilotingEvent", "moveByEnd", 0.0, 0.0, 0.0, 0.0, "notAvailable")
            return
        self._stop_move()
        p0 = self._pos()
        c, s = math.cos(self._psi), math.sin(self._psi)
        # The drone does not climb above its max altitude nor below the ground.
        z1 = min(0.0, max(-self.settings["max_altitude_m"], p0[2] + dz))
        p1 = (p0[0] + c * dx - s * dy, p0[1] + s * dx + c * dy, z1)
        duration = max(
            0.1,
            math.hypot(dx, dy) / self.settings["horizontal_speed_m_s"],
            abs(z1 - p0[2]) / self.settings["vertical_speed_m_s"],
        )
        self._generation += 1
        move = _Move(self._generation, p0, dpsi)
        self._move, self._seg = move, _Segment(self._t, self._t + duration, p0, p1)
        self._set_state("flying")
        if not self.faults.hang_moves:
            self._schedule(duration, lambda: self._end_move(move, "ok"))

    def _end_move(self, move: _Move, error: str) -> None:
        if self._move is None or self._move.generation != move.generation:
            return  # interrupted earlier
        self._move = None
        p = self._pos()
        self._seg = _Segment(self._t, self._t, p, p)
        ex, ey, ez = p[0] - move.start[0], p[1] - move.start[1], p[2] - move.start[2]
        c, s = math.cos(self._psi), math.sin(self._psi)
        done_psi = move.dpsi if error == "ok" else 0.0
        self._psi += done_psi
        self._emit(
            "ardrone3", "PilotingEvent", "moveByEnd", c * ex + s * ey, -s * ex + c * ey, ez, done_psi, error
        )
        if self.flying_state == "flying":
            self._set_state("hovering")

    def _stop_move(self) -> None:
        if self._move is not None:
            self._end_move(self._move, "interrupted")

    def _pos(self) -> tuple[float, float, float]:
        return self._seg.at(self._t)

    def _altitude(self) -> float:
        return -self._pos()[2]

    # ------------------------------------------------------------------ time and frames

    def _schedule(self, delay_s: float, fn: Callable[[], None]) -> None:
        self._order += 1
        heapq.heappush(self._queue, (self._t + delay_s, self._order, fn))

    def _advance(self, to: float) -> None:
        while True:
            t_event = self._queue[0][0] if self._queue else math.inf
            t_tick = self._next_tick if self.is_connected else math.inf
            t_stale = self._last_rx_t + STALE_REPLAY_S if self.is_connected and self._last_frame else math.inf
            t_next = min(t_event, t_tick, t_stale)
            if t_next > to:
                break
            self._t = max(self._t, t_next)
            if t_next == t_event:
                heapq.heappop(self._queue)[2]()
            elif t_next == t_tick:
                self._telemetry()
                self._next_tick += self.telemetry_period_s
            else:
                self.replay_last_frame()
        self._t = max(self._t, to)

    def _telemetry(self) -> None:
        before = int(self.battery_pct)
        if self.flying_state in (*AIRBORNE, "landing"):
            self.battery_pct = max(0.0, self.battery_pct - self.drain_pct_per_s * self.telemetry_period_s)
        if int(self.battery_pct) != before:
            self._emit("common", "CommonState", "BatteryStateChanged", int(self.battery_pct))
        self._emit("ardrone3", "PilotingState", "AltitudeChanged", self._altitude())

    def _emit(self, project: str, klass: str, name: str, *values: Value) -> None:
        spec = self._arsdk().spec(project, klass, name)
        payload = self._arsdk().encode(spec, values)
        self.events.append(
            (self._t, name, tuple(_wire(a, v) for a, v in zip(spec.args, values, strict=True)))
        )
        if self.faults.lost_contact or not self.is_connected:
            return
        data_type, buffer_id = (DATA_NO_ACK, BUFFER_NO_ACK) if spec.no_ack else (DATA_WITH_ACK, BUFFER_ACK)
        self._seq[buffer_id] = (self._seq[buffer_id] + 1) % 256
        self._deliver(data_type, buffer_id, self._seq[buffer_id], payload)

    def _deliver(self, data_type: int, buffer_id: int, seq: int, payload: bytes) -> None:
        self._last_frame = (data_type, buffer_id, seq, payload)
        self._last_rx_t = self._t
        if self._drone is not None:
            self._drone.update_sensors(data_type, buffer_id, seq, payload, ack=data_type == DATA_WITH_ACK)


__all__ = ["ArgSpec", "ArsdkDictionary", "CommandSpec", "EmulatedConnection", "Faults", "SentCommand"]
