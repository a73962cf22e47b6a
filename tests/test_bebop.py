"""The Bebop 2 link: the real pyparrot Bebop class flown over the emulated connection.

No test here sends traffic anywhere: the emulator replaces pyparrot's WifiConnection.
Tests marked ``hardware`` need a real drone and run only with DMARL_BEBOP_IP set.
"""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

from dmarl.config import CameraConfig, GridConfig
from dmarl.core.geometry import Pose
from dmarl.core.grid import DOWN, LEFT, RIGHT, UP, Cell
from dmarl.drones.bebop import BebopLink, BebopParams, CallableFrames, DroneVisionFrames, body_delta
from dmarl.drones.emulator import ArsdkDictionary, EmulatedConnection
from dmarl.drones.link import DroneLink
from dmarl.drones.safety import SafeLink, SafetyLimits, flight_guard
from dmarl.errors import LinkError, SafetyViolation

GRID = GridConfig(rows=2, cols=3, cell_m=0.5)
CAMERA = CameraConfig(width=32, height=24, fx=20.0, fy=20.0, cx=16.0, cy=12.0, tilt_deg=45.0)
BOTTOM_M = 1.5  # altitude of the bottom row; the emulated drone hovers at 1.0 m after take-off
START: Cell = (1, 0)


def viewpoint(cell: Cell) -> Pose:
    r, c = cell
    return Pose(np.eye(3), np.array([2.0, GRID.cell_m * c, BOTTOM_M + GRID.cell_m * (GRID.rows - 1 - r)]))


def frame_of(pose: Pose) -> np.ndarray:
    """A synthetic picture that encodes the pose it was asked for."""
    img = np.zeros((CAMERA.height, CAMERA.width, 3), dtype=np.uint8)
    img[0, 0] = np.round(pose.translation * 10).astype(np.uint8)
    return img


def make(
    battery_pct: float = 80.0, frames: CallableFrames | None = None, name: str = "drone_0"
) -> tuple[BebopLink, EmulatedConnection]:
    emu = EmulatedConnection(battery_pct=battery_pct)
    link = BebopLink(
        name, "+x", GRID, CAMERA, viewpoint, connection=emu, frames=frames or CallableFrames(frame_of)
    )
    return link, emu


def airborne(battery_pct: float = 80.0) -> tuple[SafeLink, BebopLink, EmulatedConnection]:
    link, emu = make(battery_pct)
    safe = SafeLink(link, GRID, SafetyLimits())
    safe.connect()
    safe.takeoff(START)
    return safe, link, emu


def test_body_frame_of_each_action() -> None:
    # Facing the face: Left/Right along the body's right axis, Up is negative down.
    assert body_delta(LEFT, 0.5) == (0.0, -0.5, 0.0, 0.0)
    assert body_delta(RIGHT, 0.5) == (0.0, 0.5, 0.0, 0.0)
    assert body_delta(UP, 0.5) == (0.0, 0.0, -0.5, 0.0)
    assert body_delta(DOWN, 0.5) == (0.0, 0.0, 0.5, 0.0)


def test_mini_flight_through_real_pyparrot() -> None:
    link, emu = make()
    assert type(link.drone).__module__ == "pyparrot.Bebop"  # the real class, over the emulator
    safe = SafeLink(link, GRID, SafetyLimits())
    safe.connect()
    assert safe.status().battery_pct == 80.0
    safe.takeoff(START)
    cells = [safe.move(a) for a in (RIGHT, RIGHT, UP)]
    picture = safe.capture(np.random.default_rng(0))
    safe.land()

    assert cells == [(1, 1), (1, 2), (0, 2)]
    assert picture.pose == viewpoint((0, 2))
    assert np.array_equal(picture.image, frame_of(viewpoint((0, 2))))
    assert [c.name for c in emu.commands] == [
        "AllStates", "OrientationV2", "MaxAltitude", "MaxDistance", "NoFlyOverMaxDistance",
        "setAutonomousFlightMaxHorizontalSpeed", "setAutonomousFlightMaxVerticalSpeed",
        "TakeOff", "moveBy", "moveBy", "moveBy", "moveBy", "Landing",
    ]  # fmt: skip
    moves = [tuple(c.args[k] for k in ("dX", "dY", "dZ", "dPsi")) for c in emu.sent("moveBy")]
    assert moves == [(0.0, 0.0, -0.5, 0.0), (0.0, 0.5, 0.0, 0.0), (0.0, 0.5, 0.0, 0.0), (0.0, 0.0, -0.5, 0.0)]
    assert emu.sent("OrientationV2")[0].args == {"tilt": -45.0, "pan": 0.0}
    assert emu.sent("MaxAltitude")[0].args == {"current": 5.0}
    assert all(c.delivered for c in emu.commands)
    # The drone flew where the grid says, and pyparrot's own sensor parser followed it.
    assert emu.flying_state == "landed" and link.drone.sensors.flying_state == "landed"
    forward, right, _ = emu.body_position_m()
    assert (forward, right) == pytest.approx((0.0, 2 * GRID.cell_m))
    status = safe.status()
    assert not status.flying and status.cell == (-1, -1) and 0 < status.battery_pct <= 80
    safe.close()
    assert not emu.is_connected


def test_emulator_names_agree_with_pyparrots_parser() -> None:
    link, emu = make()
    link.connect()
    link.apply_limits(SafetyLimits())
    link.takeoff(START)
    link.land()
    arsdk = ArsdkDictionary.of_pyparrot(link.drone)
    for c in emu.commands:
        ids = link.drone.command_parser.get_command_tuple(c.project, c.klass, c.name)
        assert arsdk.spec(c.project, c.klass, c.name).ids == ids


def test_illegal_move_raises_and_sends_nothing() -> None:
    safe, link, emu = airborne()
    sent = len(emu.commands)
    with pytest.raises(SafetyViolation, match="would leave the 2x3 grid"):
        safe.move(LEFT)  # from column 0
    with pytest.raises(SafetyViolation, match="would leave"):
        link.move(DOWN)  # the link refuses on its own too (bottom row)
    assert len(emu.commands) == sent
    assert safe.grounded is None and safe.move(UP) == (0, 0)  # still flying normally
    safe.land()


def test_move_that_never_ends_trips_the_watchdog_and_lands() -> None:
    safe, _link, emu = airborne()
    emu.faults.hang_moves = True
    with pytest.raises(LinkError, match="did not finish within 20 s") as err:
        safe.move(RIGHT)
    assert "drone_0: landed" in err.value.__notes__
    assert [c.name for c in emu.commands[-2:]] == ["moveBy", "Landing"]
    assert emu.flying_state == "landed" and not safe.status().flying
    with pytest.raises(SafetyViolation, match="grounded"):
        safe.move(RIGHT)


def test_low_battery_refuses_takeoff_and_sends_nothing() -> None:
    link, emu = make(battery_pct=20.0)
    safe = SafeLink(link, GRID, SafetyLimits(takeoff_battery_pct=50.0))
    safe.connect()
    with pytest.raises(SafetyViolation, match="battery at 20%, below the 50%"):
        safe.takeoff(START)
    assert emu.sent("TakeOff") == [] and emu.flying_state == "landed"


def test_battery_running_low_in_flight_lands() -> None:
    safe, _, emu = airborne()
    emu.set_battery(20.0)
    with pytest.raises(SafetyViolation, match="below the 25% needed to keep flying"):
        safe.move(RIGHT)
    assert emu.sent("moveBy")[-1].args["dZ"] == -0.5  # only the climb; the move was never sent
    assert emu.commands[-1].name == "Landing" and emu.flying_state == "landed"


def test_lost_contact_is_detected_and_landing_is_attempted() -> None:
    safe, _link, emu = airborne()
    emu.faults.lost_contact = True
    emu.advance(3.0)  # longer than the 2 s contact time-out
    assert not safe.status().connected
    with pytest.raises(SafetyViolation, match="lost contact") as err:
        safe.move(RIGHT)
    assert any("landing after the failure failed too" in n for n in err.value.__notes__)
    assert emu.sent("moveBy")[-1].args["dZ"] == -0.5  # the move was not sent
    landings = emu.sent("Landing")
    assert landings and not any(c.delivered for c in landings)  # tried, never heard
    assert emu.flying_state == "hovering"  # the emulated drone is still up: nothing got through


def test_replayed_stale_frame_is_ignored() -> None:
    # pyparrot's listener re-handles the last datagram after a 5 s receive time-out; a stale
    # moveByEnd must not end the next move.
    safe, link, emu = airborne()
    emu.emit("ardrone3", "PilotingEvent", "moveByEnd", 0.0, 0.5, 0.0, 0.0, "ok")
    link.drone.sensors.RelativeMoveEnded = False
    emu.replay_last_frame()
    assert link.drone.sensors.RelativeMoveEnded is False
    emu.emit("ardrone3", "PilotingEvent", "moveByEnd", 0.0, 0.5, 0.0, 0.0, "ok")  # a fresh one counts
    assert link.drone.sensors.RelativeMoveEnded is True
    safe.land()


def test_drone_stopping_short_of_a_move_is_an_error() -> None:
    link, _emu = make()
    link.connect()
    link.apply_limits(SafetyLimits(max_altitude_m=1.8))  # the drone's own ceiling, below the top row
    link.takeoff(START)
    with pytest.raises(
        LinkError, match=r"asked dX=\+0.00, dY=\+0.00, dZ=-0.50 m, the drone reports .*dZ=-0.30"
    ):
        link.move(UP)
    link.land()


def test_refused_takeoff_is_an_error() -> None:
    link, emu = make()
    emu.faults.refuse_takeoff = True
    safe = SafeLink(link, GRID, SafetyLimits())
    safe.connect()
    with pytest.raises(LinkError, match="take-off did not finish within 20 s"):
        safe.takeoff(START)
    assert safe.grounded is not None


def test_ctrl_c_lands_every_drone() -> None:
    drones = [make(name=f"drone_{i}") for i in range(2)]
    safes = [SafeLink(link, GRID, SafetyLimits()) for link, _ in drones]
    with pytest.raises(KeyboardInterrupt) as err, flight_guard(safes):
        for safe in safes:
            safe.connect()
            safe.takeoff(START)
        safes[0].move(RIGHT)
        raise KeyboardInterrupt  # Ctrl-C in flight
    assert "flight_guard: every drone is down" in err.value.__notes__
    for _, emu in drones:
        assert emu.commands[-1].name == "Landing" and emu.flying_state == "landed"


def test_frame_of_the_wrong_size_is_an_error() -> None:
    link, _ = make(frames=CallableFrames(lambda pose: np.zeros((10, 10, 3), dtype=np.uint8)))
    link.connect()
    link.takeoff(START)
    with pytest.raises(
        LinkError, match=r"frame is uint8 \(10, 10, 3\), the camera config says uint8 \(24, 32, 3\)"
    ):
        link.capture(np.random.default_rng(0))
    link.land()


def test_limits_outside_the_bebops_range_are_refused_before_sending() -> None:
    link, emu = make()
    link.connect()
    sent = len(emu.commands)
    with pytest.raises(SafetyViolation, match="max_distance_m = 5 is outside the Bebop 2's range 10-2000"):
        link.apply_limits(SafetyLimits(max_distance_m=5.0))
    assert len(emu.commands) == sent


def test_connect_failure_and_bad_address() -> None:
    with pytest.raises(LinkError, match="not an IPv4 address"):
        BebopLink("d", "+x", GRID, CAMERA, viewpoint, ip_address="bebop.local")
    link, emu = make()
    emu.faults.lost_contact = True
    with pytest.raises(LinkError, match=r"no Bebop 2 answered at 192\.168\.42\.1"):
        link.connect()
    with pytest.raises(LinkError, match="not connected"):
        link.takeoff(START)


def test_missing_zeroconf_or_pyparrot_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in [m for m in sys.modules if m == "pyparrot" or m.startswith("pyparrot.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "zeroconf", None)
    with pytest.raises(LinkError, match="needs the zeroconf package"):
        make()
    monkeypatch.setitem(sys.modules, "pyparrot", None)
    with pytest.raises(LinkError, match="needs pyparrot"):
        make()


def test_drone_vision_needs_ffmpeg(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("shutil.which", lambda name: None)
    with pytest.raises(LinkError, match="needs the ffmpeg program"):
        DroneVisionFrames().start(object())


def test_link_satisfies_the_protocol() -> None:
    link, _ = make()
    links: list[DroneLink] = [link, SafeLink(link, GRID)]
    assert [x.kind for x in links] == ["bebop", "bebop"]


# ----------------------------------------------------------------------------- real hardware

BEBOP_IP = os.environ.get("DMARL_BEBOP_IP", "")
needs_bebop = pytest.mark.skipif(not BEBOP_IP, reason="needs a real Bebop 2: set DMARL_BEBOP_IP")


@pytest.mark.hardware
@needs_bebop
def test_real_bebop_connects_and_reports_its_state() -> None:
    """On the ground only: connect, read battery and flying state, tilt the camera, close."""
    link = BebopLink(
        "hw", "+x", GRID, CAMERA, viewpoint, ip_address=BEBOP_IP, frames=CallableFrames(frame_of)
    )
    try:
        link.connect()
        status = link.status()
        assert status.connected and not status.flying
        assert 0 <= status.battery_pct <= 100
    finally:
        link.close()


@pytest.mark.hardware
@needs_bebop
@pytest.mark.skipif(
    os.environ.get("DMARL_BEBOP_FLY") != "1", reason="flies the drone: set DMARL_BEBOP_FLY=1 too"
)
def test_real_bebop_short_flight() -> None:
    """Take off to the bottom-left cell, one move right, one picture from the video, land."""
    camera = CameraConfig(width=856, height=480, fx=500.0, fy=500.0, cx=428.0, cy=240.0)
    link = BebopLink("hw", "+x", GRID, camera, viewpoint, ip_address=BEBOP_IP, params=BebopParams())
    safe = SafeLink(link, GRID, SafetyLimits())
    with flight_guard([safe]):
        try:
            safe.connect()
            safe.takeoff(START)
            assert safe.move(RIGHT) == (1, 1)
            assert safe.capture(np.random.default_rng(0)).image.shape == (480, 856, 3)
            safe.land()
        finally:
            safe.close()
