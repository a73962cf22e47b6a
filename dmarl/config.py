"""Mission configuration: frozen dataclasses, named presets, TOML loading.

Every field has a default and a docstring. A config is written whole into every recording
(``to_dict``) and read back with ``from_dict``, which rejects unknown keys and bad values,
naming the key and what is allowed. Imports: standard library only (tomllib, on first use).

Conventions (used everywhere in dmarl):
- World frame: right-handed, metres, Z up, the ground is the plane z = 0.
- Faces of the object are named by the outward direction of their normal:
  ``+x``, ``-x``, ``+y``, ``-y``.
- A grid cell is ``(row, col)``; row 0 is the top row (highest altitude), col 0 is the
  left-most column as seen by the drone facing the face.
- Actions: 0 Left (col - 1), 1 Right (col + 1), 2 Up (row - 1), 3 Down (row + 1).
"""

from __future__ import annotations

import dataclasses
import functools
import ipaddress
import math
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal, get_args, get_origin

from dmarl.errors import ConfigError

FACES: tuple[str, ...] = ("+x", "-x", "+y", "-y")
LINKS: tuple[str, ...] = ("sim", "bebop", "airsim", "replay")
REAL_LINKS: tuple[str, ...] = ("bebop",)
"""Links that fly hardware (one episode per mission; the safety layer in between)."""
WALL_CLOCK_LINKS: tuple[str, ...] = ("bebop", "airsim")
"""Links whose pictures come from outside dmarl as time passes: a mission with one of them
logs the wall clock (nanoseconds since 1970), not the simulated 2 s a step."""
ACTIONS: tuple[str, ...] = ("left", "right", "up", "down")
AIRSIM_DEFAULT_ADDRESS = "127.0.0.1:41451"
"""Where AirSim's RPC server listens by default (settings.json ``ApiServerPort``)."""


MAX_LENGTH_M = 1000.0
"""The longest cell and standoff a config may set, metres: a drone scans an object from
metres away, and lengths near the float range overflow the renderer's pixel arithmetic."""
MAX_GRID_SIDE = 1000
"""The most rows and columns a face's grid may have: the observation holds two values per
cell, and a far larger grid fills the memory before the first step."""
MAX_PICTURE_PX = 4096
"""The widest and tallest picture a camera may take, pixels (a Bebop 2's full photo is
4096 wide): the renderer holds several float arrays of the picture's size (about 2.7 GB at
4096 x 4096), and a far larger one fills the memory."""
MAX_VISIT = 10**18
"""The largest ``reward.max_visit`` (and pretraining's ``--max-visit``): a visit count enters
the observation as ``count / (max_visit + 1)`` in int64 arithmetic, and a value past int64
ended the first observation in an OverflowError traceback."""


@dataclass(frozen=True)
class GridConfig:
    rows: int = 3
    """Number of viewpoint rows on each face (row 0 is the top)."""
    cols: int = 3
    """Number of viewpoint columns on each face (col 0 is the left as the drone sees it)."""
    cell_m: float = 0.5
    """Distance between neighbouring viewpoints, metres (one move = one cell)."""

    def validate(self) -> None:
        _check(
            1 <= self.rows <= MAX_GRID_SIDE and 1 <= self.cols <= MAX_GRID_SIDE,
            "grid.rows/grid.cols",
            f"integers 1..{MAX_GRID_SIDE}",
        )
        _check(self.rows * self.cols >= 2, "grid.rows*grid.cols", "at least 2 cells")
        _check(
            0 < self.cell_m <= MAX_LENGTH_M,
            "grid.cell_m",
            f"a positive number of metres up to {MAX_LENGTH_M:g}",
        )

    @property
    def cells(self) -> int:
        return self.rows * self.cols


@dataclass(frozen=True)
class CameraConfig:
    width: int = 640
    """Picture width, pixels."""
    height: int = 480
    """Picture height, pixels."""
    fx: float = 500.0
    """Focal length along x, pixels (pinhole; COLMAP model PINHOLE)."""
    fy: float = 500.0
    """Focal length along y, pixels."""
    cx: float = 320.0
    """Principal point x, pixels."""
    cy: float = 240.0
    """Principal point y, pixels."""
    tilt_deg: float = 45.0
    """Camera pitch below the horizontal, degrees (the paper's Bebop 2 flew at 45 down)."""
    standoff_m: float = 2.0
    """Horizontal distance from the face to the plane of viewpoints, metres."""
    jpeg_quality: int = 92
    """JPEG quality of recorded pictures (1-100)."""

    def validate(self) -> None:
        _check(
            16 <= self.width <= MAX_PICTURE_PX and 16 <= self.height <= MAX_PICTURE_PX,
            "camera.width/height",
            f"16..{MAX_PICTURE_PX} pixels",
        )
        _check(self.fx > 0 and self.fy > 0, "camera.fx/fy", "positive focal lengths in pixels")
        _check(0 <= self.cx <= self.width, "camera.cx", f"0..{self.width}")
        _check(0 <= self.cy <= self.height, "camera.cy", f"0..{self.height}")
        _check(0 <= self.tilt_deg < 90, "camera.tilt_deg", "0 <= tilt < 90 degrees")
        _check(
            0 < self.standoff_m <= MAX_LENGTH_M,
            "camera.standoff_m",
            f"a positive number of metres up to {MAX_LENGTH_M:g}",
        )
        _check(1 <= self.jpeg_quality <= 100, "camera.jpeg_quality", "1..100")


SurfaceTexture = Literal["photo", "plain", "bricks"]


@dataclass(frozen=True)
class BoxSpec:
    center: tuple[float, float, float] = (0.0, 0.0, 0.5)
    """Centre of the box, world metres (z up)."""
    size: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Edge lengths along x, y, z, metres."""
    texture: SurfaceTexture = "photo"
    """What covers the box's faces: 'photo' (a piece of a real photograph, its own on every
    face), 'plain' (a smooth painted wall: next to no features) or 'bricks' (one brick laid
    again and again: features that repeat, so only the first picture of it is new)."""


@dataclass(frozen=True)
class SceneConfig:
    WRITTEN_WHEN_SET: ClassVar[frozenset[str]] = frozenset({"log_commanded_pose"})
    """Keys added after recordings existed whose default reproduces the old behaviour:
    ``to_dict`` leaves them out while at the default, so a config that does not use them
    is written (into recordings, view-store keys) exactly as before they existed."""

    name: str = "boxes"
    """Human-readable scene name."""
    boxes: tuple[BoxSpec, ...] = (
        BoxSpec(center=(0.0, 0.0, 0.45), size=(1.6, 1.2, 0.9)),
        BoxSpec(center=(0.25, 0.15, 1.15), size=(0.8, 0.7, 0.5)),
        BoxSpec(center=(-0.45, -0.2, 1.1), size=(0.5, 0.6, 0.4)),
    )
    """Axis-aligned textured boxes that make up the object; its faces are those of the
    bounding box of all boxes."""
    ground_size_m: float = 16.0
    """Side of the square textured ground centred on the object, metres."""
    ground_texture: Literal["photo", "plain"] = "photo"
    """'photo': a mosaic of photographs (features everywhere); 'plain': smooth concrete."""
    texture_px_per_m: float = 400.0
    """Texture resolution on box faces, pixels per metre."""
    featureless: bool = False
    """Render every surface a flat grey (a scene with no usable features; for tests)."""
    pose_jitter_m: float = 0.02
    """Standard deviation of the per-visit position error of a simulated drone, metres
    (0 = a revisit gives exactly the same picture)."""
    pose_jitter_deg: float = 0.5
    """Standard deviation of the per-visit attitude error, degrees."""
    jitter_variants: int = 4
    """Number of distinct jittered renders cached per viewpoint (revisits pick one)."""
    log_commanded_pose: bool = False
    """Log what a real drone knows: each picture's logged pose is the commanded viewpoint,
    while the picture is rendered from the jittered true pose, and every visit (the first
    too) takes a jittered variant (1 .. jitter_variants - 1). The true pose follows from the
    config and the recorded variant (``dmarl.recon.truth.true_poses``). Needs
    jitter_variants >= 2 and some jitter. Written into a recording's config only when on."""
    seed: int | None = None
    """Seed of the scene itself (textures, the jitter of each variant); None = the
    mission's ``seed``. Training rollouts keep one scene while every update's missions get
    their own mission seed, so each such recording still names the scene it was flown in."""

    def validate(self) -> None:
        _check(len(self.boxes) >= 1, "scene.boxes", "at least one box")
        for i, b in enumerate(self.boxes):
            _check(
                all(math.isfinite(v) for v in (*b.center, *b.size)),
                f"scene.boxes[{i}]",
                "a finite centre and size (numbers, not nan or inf)",
            )
            _check(all(s > 0 for s in b.size), f"scene.boxes[{i}].size", "positive sizes")
            _check(b.texture in get_args(SurfaceTexture), f"scene.boxes[{i}].texture", "photo, plain, bricks")
            _check(
                b.center[2] - b.size[2] / 2 >= -1e-9,
                f"scene.boxes[{i}]",
                "a box on or above the ground (z >= 0)",
            )
        _check(0 < self.ground_size_m < math.inf, "scene.ground_size_m", "a positive number")
        _check(self.texture_px_per_m > 0, "scene.texture_px_per_m", "a positive number")
        _check(self.pose_jitter_m >= 0 and self.pose_jitter_deg >= 0, "scene.pose_jitter_*", ">= 0")
        _check(self.jitter_variants >= 1, "scene.jitter_variants", "an integer >= 1")
        _check(
            not self.log_commanded_pose
            or (self.jitter_variants >= 2 and (self.pose_jitter_m > 0 or self.pose_jitter_deg > 0)),
            "scene.log_commanded_pose",
            "false, or true with jitter_variants >= 2 and pose_jitter_m or pose_jitter_deg > 0",
        )
        ok = self.seed is None or 0 <= self.seed <= MAX_SEED
        _check(ok, "scene.seed", f"an integer 0 .. {MAX_SEED} (or absent)")


@dataclass(frozen=True)
class DroneConfig:
    name: str = "drone_0"
    """Agent id of the drone (PettingZoo agent name, recording topic prefix)."""
    face: str = "+x"
    """Face of the object this drone scans: one of +x, -x, +y, -y."""
    start: tuple[int, int] = (-1, 0)
    """Start cell (row, col); negative indices count from the end, (-1, 0) = bottom-left."""
    link: str = "sim"
    """Drone link: 'sim' (simulator), 'bebop' (Parrot Bebop 2 through pyparrot), 'airsim' (a
    multirotor in AirSim or Cosys-AirSim, through the cosysairsim client) or 'replay' (a
    recording served back: set by ``dmarl fly --link replay:FILE``, which names the file)."""
    ip_address: str = "192.168.42.1"
    """IP address of a real drone (link 'bebop' only)."""
    address: str = ""
    """host:port of the AirSim RPC server (link 'airsim' only); empty = 127.0.0.1:41451,
    AirSim's default."""
    vehicle: str = ""
    """AirSim vehicle name, a key of settings.json's ``Vehicles`` (link 'airsim' only);
    empty = AirSim's default vehicle."""
    spawn_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Where the AirSim vehicle spawns: its X, Y, Z in settings.json, metres in AirSim's NED
    frame from the PlayerStart, which is dmarl's world origin (link 'airsim' only)."""
    no_fly: tuple[tuple[int, int], ...] = ()
    """Cells (row, col) the drone may never enter (an obstacle, a tree, a cell a recording
    served back never photographed); negative indices count from the end. A move into one
    is refused like a move off the grid (reward case 'no_fly'); coverage counts the other
    cells only."""

    def validate(self, grid: GridConfig) -> None:
        if not (
            isinstance(self.name, str)
            and DRONE_NAME.fullmatch(self.name) is not None
            and self.name != RESERVED_DRONE_NAME
        ):
            raise ConfigError(
                f"bad value for drones[].name: {self.name!r}; expected letters, digits, '_', '-' or '.'"
                f" (not starting with '-' or '.'), and not {RESERVED_DRONE_NAME!r}: it prefixes the"
                " drone's topics in the recording"
            )
        _check(self.face in FACES, f"drones[{self.name}].face", ", ".join(FACES))
        _check(self.link in LINKS, f"drones[{self.name}].link", ", ".join(LINKS))
        if self.address:
            _check(
                parse_host_port(self.address) is not None,
                f"drones[{self.name}].address",
                "host:port with a port 1..65535 (e.g. 127.0.0.1:41451), or empty",
            )
        for key, cell in [("start", self.start)] + [(f"no_fly[{i}]", c) for i, c in enumerate(self.no_fly)]:
            r, c = cell
            _check(
                -grid.rows <= r < grid.rows and -grid.cols <= c < grid.cols,
                f"drones[{self.name}].{key}",
                f"a cell inside the {grid.rows}x{grid.cols} grid",
            )
        blocked = self.no_fly_cells(grid)
        _check(
            self.start_cell(grid) not in blocked, f"drones[{self.name}].no_fly", "cells other than the start"
        )

    def airsim_address(self) -> tuple[str, int]:
        """(host, port) of the AirSim server of this drone."""
        parsed = parse_host_port(self.address or AIRSIM_DEFAULT_ADDRESS)
        if parsed is None:
            raise ConfigError(f"bad value for drones[{self.name}].address: expected host:port")
        return parsed

    def start_cell(self, grid: GridConfig) -> tuple[int, int]:
        return (self.start[0] % grid.rows, self.start[1] % grid.cols)

    def no_fly_cells(self, grid: GridConfig) -> frozenset[tuple[int, int]]:
        """The no-fly cells with negative indices resolved."""
        return frozenset((r % grid.rows, c % grid.cols) for r, c in self.no_fly)


ExistingReading = Literal["picture", "database"]
IllegalRule = Literal["stay", "terminate"]
Objective = Literal["features", "paper"]


@dataclass(frozen=True)
class RewardConfig:
    objective: Objective = "features"
    """Which reward a legal move earns. 'features' (default): a first visit earns the share
    of a full picture's features that is new, |N| / episode.n_features; a revisit earns
    nothing; every move costs ``step_cost``, so delaying coverage or re-photographing never
    pays (measured: docs/learning.md). 'paper': the source paper's 1 for a first visit and
    min(1, |N|/|E|) for a revisit, which pays for dithering before the last cell."""
    step_cost: float = 0.1
    """Cost of every legal move under the 'features' objective (0..1)."""
    max_visit: int = 10
    """A cell visited more than this many times before the move gives reward -1 (paper);
    1 .. ``MAX_VISIT``."""
    hamming_threshold: int = 40
    """A descriptor is new when its Hamming distance to every stored one exceeds this
    (bits of 256). 40 separates revisits from fresh pictures best at 10k-100k stored ORB
    descriptors (measured: tools/measure_threshold.py, docs/features.md); at 64 most
    never-seen descriptors already have an unrelated stored one within the threshold."""
    existing: ExistingReading = "picture"
    """What |E| in the reward min(1, |N|/|E|) counts: 'picture' = the picture's own
    descriptors (reward = share of the picture that is new; default), 'database' = the
    descriptors already in the mission database (the paper's literal wording)."""
    illegal_penalty: float = -1.0
    """Reward of a move that would leave the grid (the drone stays where it is)."""
    illegal_rule: IllegalRule = "stay"
    """What an illegal move does: 'stay' (stay in place, penalise) or 'terminate' (penalise
    and end the drone's episode). A real drone link never executes an illegal move."""

    def validate(self) -> None:
        _check(self.objective in get_args(Objective), "reward.objective", "features, paper")
        _check(0.0 <= self.step_cost <= 1.0, "reward.step_cost", "0..1")
        _check(1 <= self.max_visit <= MAX_VISIT, "reward.max_visit", f"an integer 1 .. {MAX_VISIT}")
        _check(0 <= self.hamming_threshold < 256, "reward.hamming_threshold", "0..255 bits")
        _check(self.existing in get_args(ExistingReading), "reward.existing", "picture, database")
        _check(-1.0 <= self.illegal_penalty <= 0.0, "reward.illegal_penalty", "-1..0")
        _check(self.illegal_rule in get_args(IllegalRule), "reward.illegal_rule", "stay, terminate")


@dataclass(frozen=True)
class EpisodeConfig:
    max_steps: int = 20
    """Moves per drone per episode before it is truncated."""
    end_when_covered: bool = True
    """End a drone's episode once every cell of its face has been visited."""
    n_features: int = 500
    """ORB features extracted per picture (also the full picture's worth of features that
    the 'features' objective divides by)."""
    max_pictures: int = 0
    """Picture budget per drone per episode, the start picture included: the drone's
    episode is truncated once it has taken this many (0 = no budget)."""

    def validate(self) -> None:
        _check(self.max_steps >= 1, "episode.max_steps", "an integer >= 1")
        _check(16 <= self.n_features <= 10000, "episode.n_features", "16..10000")
        _check(self.max_pictures == 0 or self.max_pictures >= 2, "episode.max_pictures", "0 (none) or >= 2")


@dataclass(frozen=True)
class SafetyLimits:
    """The safety layer's limits for every real drone (``[safety]`` in a mission TOML;
    ``dmarl.drones.safety.SafeLink`` enforces them). Simulated drones ignore them."""

    min_altitude_m: float = 0.5
    """Lowest viewpoint altitude allowed above the take-off point, metres."""
    max_altitude_m: float = 5.0
    """Highest viewpoint altitude allowed, metres; also set as the drone's own max altitude."""
    max_altitude_error_m: float = 0.5
    """Land when the measured altitude is further than this from the cell's altitude, metres
    (0 = do not compare with the cell; the min/max bounds are still checked)."""
    max_distance_m: float = 10.0
    """Radius of the drone's own geofence around its take-off point, metres (Bebop: >= 10)."""
    max_speed_m_s: float = 0.5
    """Horizontal speed limit of autonomous moves, set on the drone, m/s."""
    max_vertical_speed_m_s: float = 0.5
    """Vertical speed limit, set on the drone, m/s (Bebop: 0.5-2.5)."""
    takeoff_battery_pct: float = 50.0
    """Refuse take-off below this charge, percent (an unknown charge is refused too)."""
    land_battery_pct: float = 25.0
    """Refuse moves and land below this charge, percent."""
    connect_timeout_s: float = 30.0
    """Watchdog of connect (and of pushing the limits to the drone), seconds."""
    takeoff_timeout_s: float = 60.0
    """Watchdog of take-off including the climb to the start cell, seconds."""
    command_timeout_s: float = 30.0
    """Watchdog of one move or one capture, seconds."""
    land_timeout_s: float = 60.0
    """Watchdog of landing, seconds."""

    def validate(self) -> SafetyLimits:
        def need(ok: bool, key: str, allowed: str) -> None:
            if not ok:
                raise ConfigError(f"bad value for safety.{key}: expected {allowed}")

        for f in dataclasses.fields(self):  # inf would be no bound at all, an endless watchdog
            need(math.isfinite(getattr(self, f.name)), f.name, "a finite number")
        need(0 <= self.min_altitude_m < self.max_altitude_m, "min/max_altitude_m", "0 <= min < max metres")
        need(self.max_altitude_error_m >= 0, "max_altitude_error_m", ">= 0 metres (0 disables)")
        need(self.max_distance_m > 0, "max_distance_m", "a positive number of metres")
        speeds_ok = self.max_speed_m_s > 0 and self.max_vertical_speed_m_s > 0
        need(speeds_ok, "max_speed_m_s/max_vertical_speed_m_s", "positive speeds in m/s")
        battery_ok = 0 <= self.land_battery_pct <= self.takeoff_battery_pct <= 100
        need(battery_ok, "land_battery_pct/takeoff_battery_pct", "0 <= land <= takeoff <= 100 percent")
        for key in ("connect_timeout_s", "takeoff_timeout_s", "command_timeout_s", "land_timeout_s"):
            need(getattr(self, key) > 0, key, "a positive number of seconds")
        return self

    def within(self, cap: SafetyLimits) -> tuple[SafetyLimits, tuple[str, ...]]:
        """These limits held to ``cap``: each the stricter of the two (a higher floor, a lower
        ceiling, a slower speed, more battery, a shorter watchdog), and a line for each that
        ``cap`` tightened. An agent's own limits cap those its server sends, so a server's
        ``[safety]`` can tighten a drone's limits but never loosen them. ConfigError when no
        altitude is left between the two."""
        kept: dict[str, float] = {}
        said: list[str] = []
        for f in dataclasses.fields(self):
            mine, theirs = float(getattr(self, f.name)), float(getattr(cap, f.name))
            unchecked = f.name == "max_altitude_error_m" and 0.0 in (mine, theirs)  # 0: not compared
            higher = unchecked or f.name in _HIGHER_IS_STRICTER
            value = max(mine, theirs) if higher else min(mine, theirs)
            kept[f.name] = value
            if value != mine:
                said.append(f"safety.{f.name} {mine:g} held to {value:g}")
        if not kept["min_altitude_m"] < kept["max_altitude_m"]:
            raise ConfigError(
                f"the mission's [safety] and this agent's own limits leave no altitude to fly (at least"
                f" {kept['min_altitude_m']:g} m, at most {kept['max_altitude_m']:g} m): widen the"
                " agent's --safety limits or change the mission's"
            )
        return SafetyLimits(**kept), tuple(said)


_HIGHER_IS_STRICTER = frozenset({"min_altitude_m", "takeoff_battery_pct", "land_battery_pct"})
"""The safety limits where a higher value is the stricter (for the others a lower one is)."""


def load_safety(path: Path) -> SafetyLimits:
    """The ``[safety]`` table of a TOML file (a mission config's, or a file holding only that
    table), on top of the defaults; ConfigError naming the file when it has none or a bad one."""
    data = read_toml(path, "safety file")
    table = data.get("safety")
    if not isinstance(table, dict):
        raise ConfigError(
            f"{path} has no [safety] table: write the limits there (docs/hardware.md, 'Safety limits')"
        )
    limits: SafetyLimits = _build(SafetyLimits, table, "safety")
    return limits.validate()


@dataclass(frozen=True)
class MissionConfig:
    preset: str = "paper-boxes"
    """Name of the preset this config started from ('custom' for hand-written TOML)."""
    seed: int = 0
    """Seed of everything stochastic in a mission (policy sampling, jitter, textures)."""
    grid: GridConfig = field(default_factory=GridConfig)
    """Viewpoint grid, the same on every face."""
    camera: CameraConfig = field(default_factory=CameraConfig)
    """Camera intrinsics and mounting."""
    scene: SceneConfig = field(default_factory=SceneConfig)
    """The simulated object and ground."""
    drones: tuple[DroneConfig, ...] = (
        DroneConfig(name="drone_0", face="+x"),
        DroneConfig(name="drone_1", face="+y"),
    )
    """The drones; each scans one face."""
    reward: RewardConfig = field(default_factory=RewardConfig)
    """Reward function parameters."""
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)
    """Episode limits and feature extraction."""
    safety: SafetyLimits = field(default_factory=SafetyLimits)
    """The safety layer's limits of real drones (docs/hardware.md, "Safety limits")."""

    def validate(self) -> MissionConfig:
        # a recording holds the seed as an int64; numpy's generators take no negative seed
        _check(0 <= self.seed <= MAX_SEED, "seed", f"an integer 0 .. {MAX_SEED}")
        _check(len(self.drones) >= 1, "drones", "at least one drone")
        names = [d.name for d in self.drones]
        _check(len(set(names)) == len(names), "drones[].name", "distinct names")
        faces = [d.face for d in self.drones]
        _check(len(set(faces)) == len(faces), "drones[].face", "one drone per face")
        self.grid.validate()
        self.camera.validate()
        self.scene.validate()
        for d in self.drones:
            d.validate(self.grid)
        self.reward.validate()
        self.episode.validate()
        self.safety.validate()
        return self

    @property
    def agents(self) -> tuple[str, ...]:
        return tuple(d.name for d in self.drones)

    @property
    def scene_seed(self) -> int:
        """The seed the scene is built from: ``scene.seed``, else the mission's ``seed``."""
        return self.seed if self.scene.seed is None else self.scene.seed

    def replace(self, **changes: Any) -> MissionConfig:
        return dataclasses.replace(self, **changes).validate()


def parse_host_port(address: str, lowest_port: int = 1) -> tuple[str, int] | None:
    """(host, port) of 'host:port' ('[::1]:port' for IPv6), or None when it is not one: no
    port, a port outside ``lowest_port``..65535 (a listening address may take 0: any free
    port), an IPv6 address without its brackets (``::1:5005`` is one address, no port)."""
    host, sep, port = address.rpartition(":")
    if not sep or not host or not (port.isascii() and port.isdigit()):
        return None
    if not lowest_port <= int(port) <= 65535:
        return None
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
        try:
            if ipaddress.ip_address(host).version != 6:
                return None
        except ValueError:
            return None
    elif ":" in host:
        return None
    if not host or any(c.isspace() for c in host) or ("[" in host or "]" in host):
        return None
    return host, int(port)


MAX_SEED = 2**63 - 1
"""The largest seed: a recording stores it as an int64."""


DRONE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")
"""A drone's name prefixes its topics in a recording (``<name>/step``): letters, digits,
'_', '-' and '.', not starting with '-' or '.'; the recorder also refuses ``dmarl``, the
mission's own topic prefix."""
RESERVED_DRONE_NAME = "dmarl"


def _check(ok: bool, key: str, allowed: str) -> None:
    if not ok:
        raise ConfigError(f"bad value for {key}: expected {allowed}")


# ----------------------------------------------------------------------------- presets


def _paper_boxes() -> MissionConfig:
    """The paper's real flight: a pile of boxes as 4 faces, 2 drones on adjacent faces,
    3x3 cells of 0.5 m, camera pitched 45 degrees down."""
    return MissionConfig(preset="paper-boxes")


def _house() -> MissionConfig:
    """A larger building: 4 faces, 4 drones, 5x5 grids."""
    return MissionConfig(
        preset="house",
        grid=GridConfig(rows=5, cols=5, cell_m=1.0),
        camera=CameraConfig(tilt_deg=20.0, standoff_m=5.0),
        scene=SceneConfig(
            name="house",
            boxes=(
                BoxSpec(center=(0.0, 0.0, 2.0), size=(6.0, 5.0, 4.0)),
                BoxSpec(center=(0.0, 0.0, 4.75), size=(4.0, 3.0, 1.5)),
                BoxSpec(center=(2.0, 1.5, 5.0), size=(0.6, 0.6, 1.6)),
            ),
            ground_size_m=40.0,
            texture_px_per_m=120.0,
            pose_jitter_m=0.05,
        ),
        drones=tuple(DroneConfig(name=f"drone_{i}", face=f) for i, f in enumerate(FACES)),
        episode=EpisodeConfig(max_steps=60),
    )


def _tiny() -> MissionConfig:
    """A fast mission for tests: 2 drones, 2x3 grids, small pictures."""
    return MissionConfig(
        preset="tiny",
        grid=GridConfig(rows=2, cols=3, cell_m=0.5),
        camera=CameraConfig(width=160, height=120, fx=125.0, fy=125.0, cx=80.0, cy=60.0),
        scene=SceneConfig(texture_px_per_m=120.0, ground_size_m=10.0),
        episode=EpisodeConfig(max_steps=10, n_features=200),
    )


def _patchy() -> MissionConfig:
    """A pile whose value is uneven: plain walls below, photo-textured crates above, a brick
    pillar in front of one face, smooth concrete around, and a budget of 5 pictures per drone
    for 9 cells: where a drone goes decides what it finds."""
    return MissionConfig(
        preset="patchy",
        grid=GridConfig(rows=3, cols=3, cell_m=0.75),
        camera=CameraConfig(fx=700.0, fy=700.0, tilt_deg=15.0, standoff_m=2.5),
        scene=SceneConfig(
            name="patchy",
            boxes=(
                BoxSpec(center=(0.0, 0.0, 0.6), size=(3.0, 3.0, 1.2), texture="plain"),
                BoxSpec(center=(0.0, 0.0, 1.95), size=(3.0, 3.0, 1.5), texture="photo"),
                BoxSpec(center=(0.9, 1.7, 1.35), size=(0.6, 0.4, 2.7), texture="bricks"),
            ),
            ground_texture="plain",
            texture_px_per_m=300.0,
        ),
        episode=EpisodeConfig(max_steps=20, max_pictures=5),
    )


def _paper_boxes_real() -> MissionConfig:
    """paper-boxes as a real flight logs it: every picture is taken from a jittered true
    pose (3 cm, 1 degree per axis) while the logged pose is the commanded viewpoint, so a
    rebuild that trusts the logged poses is harmed (docs/reconstruct.md)."""
    return MissionConfig(
        preset="paper-boxes-real",
        scene=SceneConfig(pose_jitter_m=0.03, pose_jitter_deg=1.0, log_commanded_pose=True),
    )


PRESETS: dict[str, typing.Callable[[], MissionConfig]] = {
    "paper-boxes": _paper_boxes,
    "patchy": _patchy,
    "house": _house,
    "tiny": _tiny,
    "paper-boxes-real": _paper_boxes_real,
}


def preset(name: str) -> MissionConfig:
    """The named preset, validated."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}: expected one of {', '.join(PRESETS)}")
    return PRESETS[name]().validate()


# ----------------------------------------------------------------------------- dict / TOML


def to_dict(obj: Any) -> Any:
    """A plain JSON/TOML-friendly dict of a config (tuples become lists)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        quiet: frozenset[str] = getattr(type(obj), "WRITTEN_WHEN_SET", frozenset())
        return {
            f.name: to_dict(getattr(obj, f.name))
            for f in dataclasses.fields(obj)
            if not (f.name in quiet and getattr(obj, f.name) == f.default)
        }
    if isinstance(obj, (tuple, list)):
        return [to_dict(v) for v in obj]
    return obj


def _coerce(value: Any, tp: Any, key: str) -> Any:
    origin = get_origin(tp)
    if origin is Literal:
        allowed = get_args(tp)
        if value not in allowed:
            raise ConfigError(f"bad value for {key}: {value!r}; allowed: {', '.join(map(str, allowed))}")
        return value
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, dict):
            raise ConfigError(f"bad value for {key}: expected a table of {tp.__name__} fields")
        return _build(tp, value, key)
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"bad value for {key}: expected a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"bad value for {key}: expected a list of {len(args)} values")
        return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in get_args(tp) if a is not type(None)]
        if len(inner) != 1 or len(get_args(tp)) != 2:
            raise ConfigError(f"unsupported config type at {key}")  # pragma: no cover
        return None if value is None else _coerce(value, inner[0], key)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"bad value for {key}: {value!r}; expected true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"bad value for {key}: {value!r}; expected an integer")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"bad value for {key}: {value!r}; expected a number")
        if not math.isfinite(value):  # TOML has inf and nan; no setting means either
            raise ConfigError(f"bad value for {key}: {value!r}; expected a finite number (not inf or nan)")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"bad value for {key}: {value!r}; expected a string")
        return value
    raise ConfigError(f"unsupported config type at {key}")  # pragma: no cover


@functools.cache
def _fields_of(cls: type) -> tuple[dict[str, Any], tuple[str, ...]]:
    """A config dataclass's resolved type hints and field names (resolving them is slow, and
    every rollout task rebuilds its config)."""
    return typing.get_type_hints(cls), tuple(f.name for f in dataclasses.fields(cls))


def _build(cls: type, data: dict[str, Any], prefix: str) -> Any:
    hints, names = _fields_of(cls)
    unknown = sorted(set(data) - set(names))
    if unknown:
        where = f"{prefix}." if prefix else ""
        raise ConfigError(f"unknown config key {where}{unknown[0]}: allowed keys are {', '.join(names)}")
    kwargs = {}
    for name in names:
        if name in data:
            key = f"{prefix}.{name}" if prefix else name
            kwargs[name] = _coerce(data[name], hints[name], key)
    return cls(**kwargs)


def from_dict(data: dict[str, Any], base: MissionConfig | None = None) -> MissionConfig:
    """A validated config from a dict, on top of ``base`` (or the preset it names).

    Tables are merged field by field into the base; lists (boxes, drones) replace it.
    """
    data = dict(data)
    if base is None:
        base = preset(str(data.get("preset", "paper-boxes")))
    merged = _merge(to_dict(base), data)
    cfg: MissionConfig = _build(MissionConfig, merged, "")
    return cfg.validate()


LEGACY_VALUES: dict[str, dict[str, Any]] = {"reward": {"objective": "paper"}}
"""Values of keys added after recordings already existed, as those recordings were flown:
a recorded config lacking ``reward.objective`` was flown under the paper's reward. (Keys
whose default reproduces the old behaviour, such as ``episode.max_pictures`` = 0 or
``scene.seed`` = None, need no entry.)"""


def from_recorded_dict(data: dict[str, Any]) -> MissionConfig:
    """The config a recording was flown with, from the full config written into it.

    Keys the recording lacks were added to dmarl after it was written; they take the value
    that reproduces how it was flown (``LEGACY_VALUES``), not today's default.
    """
    data = dict(data)
    for table, values in LEGACY_VALUES.items():
        sub = data.get(table)
        if isinstance(sub, dict):
            data[table] = {**values, **sub}
    return from_dict(data)


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


MAX_TEXT_FILE_BYTES = 16 * 2**20
"""The most a config, token or certificate file is read of: such a file is kilobytes, and a
wrong path (a device such as /dev/zero, a huge file) would otherwise be read into memory
whole, until the machine's memory is full."""


def _too_large(path: Path, what: str) -> ConfigError:
    """The error of a settings file larger than any is."""
    size = f"{MAX_TEXT_FILE_BYTES // 2**20} MB"
    return ConfigError(f"{what} {path} holds more than {size}: it is not a {what}; check the path")


def read_small_file(path: Path, what: str) -> bytes:
    """The bytes of a file that holds a few settings; ConfigError (naming ``what`` and the
    file) when it holds more than ``MAX_TEXT_FILE_BYTES``. OSError as ``open`` raises it."""
    with open(path, "rb") as f:
        data = f.read(MAX_TEXT_FILE_BYTES + 1)
    if len(data) > MAX_TEXT_FILE_BYTES:
        raise _too_large(path, what)
    return data


def read_toml(path: Path, what: str = "config file") -> dict[str, Any]:
    """The tables of a TOML file; ConfigError naming the file when it is missing or bad."""
    try:
        with open(path, encoding="utf-8") as f:  # text mode, as read_text: universal newlines
            text = f.read(MAX_TEXT_FILE_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(f"{what} {path} not found: check the path") from None
    except IsADirectoryError:  # also an empty --config "", which the command line reads as "."
        raise ConfigError(f"{what} {path} is a folder, not a file: give the TOML file's path") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{what} {path} is not a text file (not UTF-8): expected a TOML file") from None
    except OSError as e:
        raise ConfigError(f"cannot read {what} {path}: {e.strerror}") from None
    if len(text) > MAX_TEXT_FILE_BYTES:
        raise _too_large(path, what)
    import tomllib  # here, not at the top: a command that reads no TOML does not load it

    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path} is not valid TOML: {e}") from None


def load_toml(path: Path) -> MissionConfig:
    """Load a mission TOML file (keys as in ``to_dict``; ``preset`` picks the base)."""
    return from_dict(read_toml(path))
