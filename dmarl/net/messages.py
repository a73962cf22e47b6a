"""The messages between ``dmarl serve`` and ``dmarl agent``, defined on the recording's field
machinery (``dmarl.log.fields``) and carried as protobuf built from those fields
(``dmarl.log.schema.register_message``): the same kinds, coercion and wire types as the
recording's own messages, nothing hand-written, no code generation.

The server sends ``Command`` messages (package ``dmarl.net``), the agent answers with
``Reply`` messages, on one bidirectional stream per agent. Every command carries a sequence
number; the reply carries the same one, so a command re-sent after a reconnection is
recognised and answered again rather than flown twice.

``decode_command`` / ``decode_reply`` never raise: malformed bytes become a ``Malformed``
value the receiver answers with an error. Imports: numpy, protobuf (through dmarl.log.schema),
dmarl.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from google.protobuf.message import DecodeError

from dmarl.core.geometry import Pose
from dmarl.drones.link import LinkStatus, Picture
from dmarl.log import schema
from dmarl.log.fields import EventBase, F32Array, U8Array, array_meta

PROTOCOL_VERSION = 1
MAX_MESSAGE_BYTES = 8 * 1024 * 1024
"""Largest message either side accepts (a picture is a JPEG of some 100 KB); gRPC refuses a
bigger one with RESOURCE_EXHAUSTED."""
SERVICE = "dmarl.net.Mission"
METHOD = f"/{SERVICE}/Fly"

OPS = ("welcome", "refuse", "connect", "takeoff", "move", "capture", "land", "status", "hold", "done")
"""Commands: welcome (the hello was accepted: carries the mission config), refuse (the
stream is refused or a message was bad: carries why; the stream ends), the drone link's
calls, hold (a keep-alive: stay where you are), done (the mission is over: land, exit)."""
REPLY_OPS = ("hello", "ok", "error", "malformed")
ERROR_KINDS = ("", "link", "safety", "protocol")


def _identity() -> Pose:
    return Pose(np.eye(3), np.zeros(3))


@dataclass(frozen=True, eq=False)
class Command(EventBase):
    """Server to agent."""

    topic: ClassVar[str] = ""
    t_ns: int = 0
    """Server wall clock when sent, ns (diagnostics only)."""
    seq: int = 0
    """Sequence number of the command on this drone (0 for welcome/refuse/hold)."""
    op: str = field(default="hold", metadata={"choices": OPS})
    action: int = -1
    """move: 0 left, 1 right, 2 up, 3 down."""
    cell: tuple[int, int] = (0, 0)
    """takeoff: the start cell."""
    variant: int = -1
    """capture (and move with then_capture): the jitter variant the server drew (simulated
    drones; -1 = none)."""
    then_capture: bool = False
    """move: take the picture at the new cell and send it with the reply (one round trip
    per step instead of two)."""
    config_json: str = ""
    """welcome: the mission config (``config.to_dict`` as JSON)."""
    watchdog_s: float = 0.0
    """welcome: land when no command came for this long while flying, seconds."""
    message: str = ""
    """refuse: why."""


@dataclass(frozen=True, eq=False)
class Reply(EventBase):
    """Agent to server."""

    topic: ClassVar[str] = ""
    t_ns: int = 0
    seq: int = 0
    """The command answered (hello: the last command this agent answered)."""
    op: str = field(default="ok", metadata={"choices": REPLY_OPS})
    protocol: int = PROTOCOL_VERSION
    drone: str = ""
    """hello: the drone this agent flies."""
    agent: str = ""
    """hello: the agent's identity (host and process)."""
    kind: str = ""
    """hello: the drone's link kind (sim, bebop, ...); '' = whatever the mission config says."""
    connected: bool = True
    flying: bool = False
    battery_pct: float = 100.0
    cell: tuple[int, int] = (0, 0)
    error: str = ""
    error_kind: str = field(default="", metadata={"choices": ERROR_KINDS})
    has_picture: bool = False
    jpeg: bytes = b""
    width: int = 0
    height: int = 0
    variant: int = 0
    view: str = ""
    has_features: bool = False
    pose: Pose = field(default_factory=_identity)
    keypoints: F32Array = field(
        default_factory=lambda: np.zeros((0, 4), np.float32), metadata=array_meta("float32", 4)
    )
    descriptors: U8Array = field(
        default_factory=lambda: np.zeros((0, 32), np.uint8), metadata=array_meta("uint8", 32)
    )

    @property
    def n(self) -> int:
        return len(self.keypoints)

    def status(self) -> LinkStatus:
        return LinkStatus(self.connected, self.flying, self.battery_pct, self.cell)


_COMMAND = schema.register_message(Command, "dmarl.net.Command")
_REPLY = schema.register_message(Reply, "dmarl.net.Reply")


@dataclass(frozen=True)
class Malformed:
    """Bytes that are not a message of this protocol."""

    reason: str


def encode(msg: Command | Reply) -> bytes:
    data: bytes = schema.to_dmarl_message(msg).SerializeToString()  # type: ignore[arg-type]
    return data


def _decode(data: bytes, cls: type[Any], proto: Any) -> Any:
    try:
        raw = proto()
        raw.ParseFromString(bytes(data))
        return schema.from_dmarl_message(cls, raw)
    except (DecodeError, ValueError, TypeError, OverflowError) as e:
        return Malformed(f"not a {cls.__name__} message: {e}")
    except Exception as e:  # any other failure of a hostile message is still a bad message
        return Malformed(f"not a {cls.__name__} message: {type(e).__name__}: {e}")


def decode_command(data: bytes) -> Command | Malformed:
    out: Command | Malformed = _decode(data, Command, _COMMAND)
    return out


def decode_reply(data: bytes) -> Reply | Malformed:
    out: Reply | Malformed = _decode(data, Reply, _REPLY)
    return out


def picture_reply(seq: int, pic: Picture, status: LinkStatus, jpeg: bytes) -> Reply:
    """The reply to a capture: the picture as JPEG, its pose and, when the link had them, its
    features and its identity as a known view."""
    kps, desc = pic.keypoints, pic.descriptors
    feats = kps is not None and desc is not None
    return Reply(
        seq=seq,
        op="ok",
        connected=status.connected,
        flying=status.flying,
        battery_pct=status.battery_pct,
        cell=status.cell,
        has_picture=True,
        jpeg=jpeg,
        width=int(pic.image.shape[1]),
        height=int(pic.image.shape[0]),
        variant=pic.variant,
        view=pic.view or "",
        has_features=feats,
        pose=pic.pose,
        keypoints=kps if kps is not None and desc is not None else np.zeros((0, 4), np.float32),
        descriptors=desc if kps is not None and desc is not None else np.zeros((0, 32), np.uint8),
    )


def picture_of(reply: Reply, image: U8Array) -> Picture:
    """The Picture a capture reply carries (``image``: its JPEG decoded by the caller)."""
    return Picture(
        image=image,
        pose=reply.pose,
        variant=reply.variant,
        keypoints=reply.keypoints if reply.has_features else None,
        descriptors=reply.descriptors if reply.has_features else None,
        jpeg=reply.jpeg,
        view=reply.view or None,
    )
