"""The safety layer: pure checks, SafeLink around a fake link, land_all and flight_guard."""

from __future__ import annotations

import math
import threading
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from dmarl.config import GridConfig
from dmarl.core import grid as gridlib
from dmarl.core.geometry import Pose
from dmarl.core.grid import DOWN, LEFT, RIGHT, UP, Cell
from dmarl.drones.link import LinkStatus, Picture
from dmarl.drones.safety import (
    SafeLink,
    SafetyLimits,
    check_altitude_reading,
    check_altitudes,
    check_battery,
    flight_guard,
    geofence,
    land_all,
)
from dmarl.errors import ConfigError, LinkError, SafetyViolation

GRID = GridConfig(rows=3, cols=3, cell_m=0.5)


def altitude(cell: Cell) -> float:
    return 1.0 + 0.5 * (GRID.rows - 1 - cell[0])


class FakeLink:
    """A drone link that records what it is asked and does what the test tells it."""

    kind = "fake"

    def __init__(self, name: str = "fake", battery_pct: float = 90.0) -> None:
        self.name, self.face = name, "+x"
        self.battery_pct, self.connected, self.flying = battery_pct, True, False
        self.cell: Cell = (-1, -1)
        self.calls: list[str] = []
        self.on_move: Callable[[int], Cell] | None = None
        self.on_land: Callable[[], None] | None = None

    def connect(self) -> None:
        self.calls.append("connect")

    def takeoff(self, start: Cell) -> None:
        self.calls.append(f"takeoff {start}")
        self.cell, self.flying = start, True

    def move(self, action: int) -> Cell:
        self.calls.append(f"move {action}")
        self.cell = self.on_move(action) if self.on_move else gridlib.move(self.cell, action)
        return self.cell

    def capture(self, rng: np.random.Generator) -> Picture:
        self.calls.append("capture")
        return Picture(np.zeros((2, 2, 3), np.uint8), Pose(np.eye(3), np.zeros(3)))

    def land(self) -> None:
        self.calls.append("land")
        if self.on_land:
            self.on_land()
        self.flying = False

    def status(self) -> LinkStatus:
        return LinkStatus(self.connected, self.flying, self.battery_pct, self.cell)

    def close(self) -> None:
        self.calls.append("close")


class AltitudeLink(FakeLink):
    """A fake that also knows its cells' altitudes and measures its own (KnowsAltitude)."""

    def __init__(self, measured_m: float | None = None) -> None:
        super().__init__()
        self.measured_m = measured_m
        self.limits: SafetyLimits | None = None

    def cell_altitude_m(self, cell: Cell) -> float:
        return altitude(cell)

    def measured_altitude_m(self) -> float | None:
        return self.measured_m if self.measured_m is not None else altitude(self.cell)

    def apply_limits(self, limits: SafetyLimits) -> None:
        self.limits = limits


def flying(link: FakeLink, limits: SafetyLimits | None = None, start: Cell = (2, 0)) -> SafeLink:
    safe = SafeLink(link, GRID, limits)
    safe.connect()
    safe.takeoff(start)
    return safe


# ----------------------------------------------------------------------------- pure checks


@pytest.mark.parametrize(
    ("change", "key"),
    [
        ({"min_altitude_m": 6.0}, "min/max_altitude_m"),
        ({"max_altitude_error_m": -1.0}, "max_altitude_error_m"),
        ({"max_speed_m_s": 0.0}, "max_speed_m_s"),
        ({"land_battery_pct": 60.0}, "land_battery_pct/takeoff_battery_pct"),
        ({"command_timeout_s": 0.0}, "command_timeout_s"),
    ],
)
def test_bad_limits_are_config_errors(change: dict[str, float], key: str) -> None:
    with pytest.raises(ConfigError, match=f"bad value for safety.{key}"):
        SafetyLimits(**change).validate()  # type: ignore[arg-type]


@given(st.integers(1, 6), st.integers(1, 6), st.data())
def test_geofence_allows_exactly_the_legal_moves(rows: int, cols: int, data: st.DataObject) -> None:
    grid = GridConfig(rows=rows, cols=cols)
    cell = (data.draw(st.integers(0, rows - 1)), data.draw(st.integers(0, cols - 1)))
    for action, legal in enumerate(gridlib.legal_mask(cell, rows, cols)):
        if legal:
            assert geofence(grid, cell, action) == gridlib.move(cell, action)
        else:
            with pytest.raises(SafetyViolation, match="would leave"):
                geofence(grid, cell, action)


@pytest.mark.parametrize("action", [-1, 4, 1.0, "left"])
def test_geofence_rejects_what_is_not_an_action(action: object) -> None:
    with pytest.raises(SafetyViolation, match="is not one of 0 left"):
        geofence(GRID, (1, 1), action)  # type: ignore[arg-type]


def test_altitude_preflight_names_every_bad_cell() -> None:
    check_altitudes(GRID, altitude, SafetyLimits(min_altitude_m=1.0, max_altitude_m=2.0))
    with pytest.raises(SafetyViolation, match=r"\(0, 0\) at 2.00 m, \(0, 1\) at 2.00 m, \(0, 2\) at 2.00 m$"):
        check_altitudes(GRID, altitude, SafetyLimits(min_altitude_m=1.0, max_altitude_m=1.9))


def test_battery_and_altitude_readings() -> None:
    check_battery(50.0, 50.0, "take off")
    with pytest.raises(SafetyViolation, match="battery at 49%, below the 50% needed to take off"):
        check_battery(49.0, 50.0, "take off")
    with pytest.raises(SafetyViolation, match="battery charge unknown"):
        check_battery(math.nan, 0.0, "take off")
    limits = SafetyLimits(min_altitude_m=1.0, max_altitude_m=3.0, max_altitude_error_m=0.5)
    check_altitude_reading(3.4, 3.0, limits)
    with pytest.raises(SafetyViolation, match="outside the bounds"):
        check_altitude_reading(3.6, None, limits)
    with pytest.raises(SafetyViolation, match=r"the cell is at 2\.00 m"):
        check_altitude_reading(1.4, 2.0, limits)
    check_altitude_reading(1.4, 2.0, SafetyLimits(max_altitude_error_m=0.0))  # 0 = no comparison


# ----------------------------------------------------------------------------- SafeLink


def test_illegal_move_never_reaches_the_link() -> None:
    link = FakeLink()
    safe = flying(link)
    with pytest.raises(SafetyViolation, match="move left from cell \\(2, 0\\) would leave the 3x3 grid"):
        safe.move(LEFT)
    with pytest.raises(SafetyViolation, match="would leave"):
        safe.move(DOWN)
    assert link.calls == ["connect", "takeoff (2, 0)"]
    assert safe.move(RIGHT) == (2, 1)


def test_move_before_takeoff_and_bad_start_are_refused() -> None:
    link = FakeLink()
    safe = SafeLink(link, GRID)
    with pytest.raises(SafetyViolation, match="move before take-off"):
        safe.move(UP)
    with pytest.raises(SafetyViolation, match="start cell \\(3, 0\\) is outside"):
        safe.takeoff((3, 0))
    assert link.calls == []


@pytest.mark.parametrize(
    ("battery", "connected", "message"),
    [
        (30.0, True, "battery at 30%"),
        (math.nan, True, "battery charge unknown"),
        (90.0, False, "not in contact"),
    ],
)
def test_takeoff_refused(battery: float, connected: bool, message: str) -> None:
    link = FakeLink(battery_pct=battery)
    link.connected = connected
    with pytest.raises(SafetyViolation, match=message):
        SafeLink(link, GRID).takeoff((2, 0))
    assert not any(c.startswith("takeoff") for c in link.calls)


def test_takeoff_refused_when_a_cell_is_out_of_altitude_bounds() -> None:
    link = AltitudeLink()
    with pytest.raises(SafetyViolation, match="cells outside the altitude bounds"):
        SafeLink(link, GRID, SafetyLimits(max_altitude_m=1.5)).takeoff((2, 0))
    assert link.calls == []


def test_connect_pushes_the_limits_to_links_that_take_them() -> None:
    link = AltitudeLink()
    limits = SafetyLimits(max_altitude_m=4.0)
    SafeLink(link, GRID, limits).connect()
    assert link.limits == limits


def test_watchdog_lands_and_grounds_a_hung_drone() -> None:
    link, release = FakeLink(), threading.Event()
    safe = flying(link, SafetyLimits(command_timeout_s=0.05))
    link.on_move = lambda action: (release.wait(), (0, 0))[1]
    try:
        with pytest.raises(
            SafetyViolation, match="watchdog: fake: move right to cell \\(2, 1\\) did not complete"
        ):
            safe.move(RIGHT)
        assert link.calls[-2:] == ["move 1", "land"]
        assert safe.grounded is not None
        with pytest.raises(SafetyViolation, match="grounded"):
            safe.capture(np.random.default_rng(0))
        assert "capture" not in link.calls
    finally:
        release.set()


def test_link_error_in_flight_lands_and_is_re_raised() -> None:
    link = FakeLink()
    safe = flying(link)

    def broken(action: int) -> Cell:
        raise LinkError("motor fault")

    link.on_move = broken
    with pytest.raises(LinkError, match="motor fault") as err:
        safe.move(UP)
    assert err.value.__notes__ == ["fake: landed"]
    assert link.calls[-1] == "land" and not link.flying


def test_landing_failure_is_reported_on_the_original_error() -> None:
    link = FakeLink()
    safe = flying(link)
    link.battery_pct = 10.0

    def fails() -> None:
        raise LinkError("no answer")

    link.on_land = fails
    with pytest.raises(SafetyViolation, match="below the 25% needed to keep flying") as err:
        safe.move(UP)
    assert err.value.__notes__ == ["fake: landing after the failure failed too: no answer"]
    assert "move 2" not in link.calls


def test_drone_ending_in_the_wrong_cell_or_altitude_is_landed() -> None:
    link = FakeLink()
    safe = flying(link)
    link.on_move = lambda action: (0, 0)
    with pytest.raises(SafetyViolation, match="ended at cell \\(0, 0\\)"):
        safe.move(UP)
    assert link.calls[-1] == "land"

    high = AltitudeLink()
    safe = flying(high, SafetyLimits(max_altitude_m=3.0, max_altitude_error_m=0.5))
    high.measured_m = 2.9  # drifting up while the grid says 1.0 m
    with pytest.raises(SafetyViolation, match=r"measured altitude 2\.90 m, the cell is at 1\.00 m"):
        safe.move(RIGHT)
    assert high.calls[-1] == "land"


def test_keyboard_interrupt_grounds_without_landing_one_drone_first() -> None:
    link = FakeLink()
    safe = flying(link)

    def interrupted(action: int) -> Cell:
        raise KeyboardInterrupt

    link.on_move = interrupted
    with pytest.raises(KeyboardInterrupt):
        safe.move(UP)
    assert "land" not in link.calls and safe.grounded == "interrupted during move up to cell (1, 0)"


# ----------------------------------------------------------------------------- every drone


def test_land_all_lands_the_flying_even_when_one_fails() -> None:
    up, down, broken, hung = FakeLink("up"), FakeLink("down"), FakeLink("broken"), FakeLink("hung")
    for link in (up, broken, hung):
        link.flying = True
    release = threading.Event()

    def fails() -> None:
        raise LinkError("radio silent")

    broken.on_land = fails
    hung.on_land = lambda: (release.wait(), None)[1]
    try:
        outcome = land_all({"up": up, "down": down, "broken": broken, "hung": hung}, timeout_s=0.1)
    finally:
        release.set()
    assert outcome == {
        "up": None,
        "down": None,
        "broken": "LinkError: radio silent",
        "hung": "landing did not finish within 0.1 s",
    }
    assert up.calls == ["land"] and down.calls == []


def test_land_all_lands_the_others_while_one_drone_does_not_answer_its_status() -> None:
    # the status of every drone was asked first, one after the other: a remote drone whose
    # agent hung held every other landing back for its reply time-out
    class Silent(FakeLink):
        def __init__(self, name: str, release: threading.Event) -> None:
            super().__init__(name)
            self.release = release

        def status(self) -> LinkStatus:
            self.release.wait(10)
            raise LinkError(f"{self.name}: no reply")

    release, landed = threading.Event(), threading.Event()
    silent, other = Silent("silent", release), FakeLink("other")
    other.flying = True
    other.on_land = landed.set
    result: dict[str, str | None] = {}
    thread = threading.Thread(target=lambda: result.update(land_all([silent, other], timeout_s=20)))
    thread.start()
    try:
        assert landed.wait(5), "the other drone waited for the silent one's status"
    finally:
        release.set()
        thread.join(20)
    assert result == {"silent": None, "other": None}
    assert silent.calls == ["land"] and other.calls == ["land"]  # no answer: landed to be safe


def test_flight_guard_lands_everyone_on_an_error() -> None:
    links = [FakeLink(f"d{i}") for i in range(3)]
    with pytest.raises(RuntimeError, match="controller bug") as err, flight_guard(links):
        for link in links:
            SafeLink(link, GRID).takeoff((2, 0))
        raise RuntimeError("controller bug")
    assert err.value.__notes__ == ["flight_guard: every drone is down"]
    assert all(link.calls[-1] == "land" and not link.flying for link in links)


def test_flight_guard_lands_stragglers_at_the_end_and_reports_failures() -> None:
    link = FakeLink()
    with flight_guard([link]):
        link.takeoff((2, 0))
    assert link.calls[-1] == "land"

    def fails() -> None:
        raise LinkError("no answer")

    link.takeoff((2, 0))
    link.on_land = fails
    with (
        pytest.raises(LinkError, match="landing failed after the mission: fake: LinkError: no answer"),
        flight_guard([link]),
    ):
        pass
