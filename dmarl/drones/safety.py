"""The safety layer between the mission controller and every real drone link.

``SafeLink`` wraps a ``DroneLink`` and enforces, before anything reaches the drone:

- **geofence**: a move whose target cell is outside the grid raises ``SafetyViolation``
  and nothing is sent; the start cell must be inside the grid;
- **altitude bounds**: before take-off every cell's altitude must lie within
  [min_altitude_m, max_altitude_m]; after each move the drone's measured altitude must be
  within the bounds and near its cell's (links that report it), else it is landed;
- **speed bounds and the drone's own limits**: links that can (``AppliesLimits``, e.g. the
  Bebop link) get the limits pushed to the drone at connect: max altitude, geofence radius,
  horizontal and vertical speed of autonomous moves;
- **battery**: take-off is refused below ``takeoff_battery_pct`` (or when the charge is
  unknown); a move is refused below ``land_battery_pct`` and the drone is landed;
- **watchdog**: every command runs under a wall-clock deadline; one that does not complete
  lands the drone, and the drone stays *grounded* (only land/status/close are allowed);
- **lost contact**: a link reporting ``connected=False`` before a move is landed;
- **any error in flight** lands that drone; ``flight_guard(links)`` lands every drone on
  Ctrl-C (KeyboardInterrupt), on any exception and at the end of the block.

The checks are pure functions (``geofence``, ``check_altitudes``, ``check_battery``, ...)
testable without any link. Imports: the standard library, dmarl.config, dmarl.core,
dmarl.drones.link, dmarl.errors, dmarl.stopping.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from typing import Protocol, TypeVar, runtime_checkable

import numpy as np

from dmarl.config import ACTIONS, GridConfig, SafetyLimits
from dmarl.core import grid as gridlib
from dmarl.core.grid import Cell
from dmarl.drones.link import DroneLink, LinkStatus, Picture
from dmarl.errors import LinkError, SafetyViolation
from dmarl.stopping import stop_reason

T = TypeVar("T")


# ----------------------------------------------------------------------------- pure checks


def geofence(grid: GridConfig, cell: Cell, action: int, who: str = "drone") -> Cell:
    """The cell one move away, or SafetyViolation when the move would leave the grid."""
    if not isinstance(action, (int, np.integer)) or not 0 <= int(action) < gridlib.N_ACTIONS:
        raise SafetyViolation(
            f"{who}: action {action!r} is not one of 0 left, 1 right, 2 up, 3 down; nothing sent"
        )
    if not gridlib.inside(cell, grid.rows, grid.cols):
        raise SafetyViolation(f"{who}: current cell {cell} is outside the {grid.rows}x{grid.cols} grid")
    target = gridlib.move(cell, int(action))
    if not gridlib.inside(target, grid.rows, grid.cols):
        raise SafetyViolation(
            f"{who}: move {ACTIONS[int(action)]} from cell {cell} would leave the "
            f"{grid.rows}x{grid.cols} grid (to {target}); nothing was sent"
        )
    return target


def check_start(grid: GridConfig, cell: Cell, who: str = "drone") -> None:
    if not gridlib.inside(cell, grid.rows, grid.cols):
        raise SafetyViolation(f"{who}: start cell {cell} is outside the {grid.rows}x{grid.cols} grid")


def check_altitudes(
    grid: GridConfig, altitude_of: Callable[[Cell], float], limits: SafetyLimits, who: str = "drone"
) -> None:
    """Every cell of the grid must lie within the altitude bounds."""
    bad = []
    for r in range(grid.rows):
        for c in range(grid.cols):
            z = float(altitude_of((r, c)))
            if not limits.min_altitude_m <= z <= limits.max_altitude_m:
                bad.append(f"{(r, c)} at {z:.2f} m")
    if bad:
        raise SafetyViolation(
            f"{who}: cells outside the altitude bounds "
            f"{limits.min_altitude_m:g}-{limits.max_altitude_m:g} m: " + ", ".join(bad)
        )


def check_battery(pct: float, threshold_pct: float, doing: str, who: str = "drone") -> None:
    """Refuse ``doing`` when the charge is below the threshold or unknown (NaN)."""
    if math.isnan(pct):
        raise SafetyViolation(f"{who}: battery charge unknown; refusing to {doing}")
    if pct < threshold_pct:
        raise SafetyViolation(
            f"{who}: battery at {pct:.0f}%, below the {threshold_pct:.0f}% needed to {doing}"
        )


def check_altitude_reading(
    measured_m: float, expected_m: float | None, limits: SafetyLimits, who: str = "drone"
) -> None:
    """A measured altitude must be within the bounds (with the error margin) and, when the
    cell's altitude is known and ``max_altitude_error_m > 0``, near it."""
    margin = limits.max_altitude_error_m
    if not limits.min_altitude_m - margin <= measured_m <= limits.max_altitude_m + margin:
        raise SafetyViolation(
            f"{who}: measured altitude {measured_m:.2f} m is outside the bounds "
            f"{limits.min_altitude_m:g}-{limits.max_altitude_m:g} m (margin {margin:g} m)"
        )
    if expected_m is not None and margin > 0 and abs(measured_m - expected_m) > margin:
        raise SafetyViolation(
            f"{who}: measured altitude {measured_m:.2f} m, the cell is at {expected_m:.2f} m "
            f"(more than {margin:g} m off)"
        )


# ----------------------------------------------------------------------------- optional link abilities


@runtime_checkable
class AppliesLimits(Protocol):
    """A link that can set the limits on the drone itself."""

    def apply_limits(self, limits: SafetyLimits) -> None: ...


@runtime_checkable
class KnowsAltitude(Protocol):
    """A link that knows its cells' altitudes and measures the drone's."""

    def cell_altitude_m(self, cell: Cell) -> float: ...

    def measured_altitude_m(self) -> float | None: ...


def run_with_deadline(
    fn: Callable[[], T], timeout_s: float, what: str, error: type[LinkError] = SafetyViolation
) -> T:
    """Run ``fn`` in a daemon thread and wait at most ``timeout_s`` wall-clock seconds.

    On time-out raises ``error``; the thread is left running (Python threads cannot be
    killed), which is why a timed-out link is grounded. Exceptions of ``fn`` are re-raised.
    """
    result: list[T] = []
    failure: list[BaseException] = []
    done = threading.Event()

    def target() -> None:
        try:
            result.append(fn())
        except BaseException as e:  # handed to the caller
            failure.append(e)
        finally:
            done.set()

    threading.Thread(target=target, name=f"dmarl {what}", daemon=True).start()
    if not done.wait(timeout_s):
        raise error(f"watchdog: {what} did not complete within {timeout_s:g} s")
    if failure:
        raise failure[0]
    return result[0]


# ----------------------------------------------------------------------------- the wrapper


class SafeLink:
    """A ``DroneLink`` with the safety rules of the module docstring around ``link``.

    ``cell_altitude_m`` gives the altitude of each cell (defaults to the link's own
    ``cell_altitude_m`` when it has one); without it the altitude bounds are only checked
    against measured altitudes.
    """

    def __init__(
        self,
        link: DroneLink,
        grid: GridConfig,
        limits: SafetyLimits | None = None,
        cell_altitude_m: Callable[[Cell], float] | None = None,
    ) -> None:
        self.link = link
        self.name, self.face, self.kind = link.name, link.face, link.kind
        self.grid = grid
        self.limits = (limits if limits is not None else SafetyLimits()).validate()
        if cell_altitude_m is None and isinstance(link, KnowsAltitude):
            cell_altitude_m = link.cell_altitude_m
        self._altitude_of = cell_altitude_m
        self._cell: Cell | None = None
        self.grounded: str | None = None
        """Why this drone may no longer take off, move or capture (None while it may)."""

    # -- DroneLink

    def connect(self) -> None:
        lim = self.limits
        self._run(self.link.connect, lim.connect_timeout_s, "connect", land_on_error=False)
        link = self.link
        if isinstance(link, AppliesLimits):
            self._run(lambda: link.apply_limits(lim), lim.connect_timeout_s, "set the drone's limits",
                      land_on_error=False)  # fmt: skip

    def takeoff(self, start: Cell) -> None:
        self._refuse_if_grounded("take off")
        check_start(self.grid, start, self.name)
        if self._altitude_of is not None:
            check_altitudes(self.grid, self._altitude_of, self.limits, self.name)
        status = self.link.status()
        if not status.connected:
            raise SafetyViolation(f"{self.name}: not in contact with the drone; refusing to take off")
        check_battery(status.battery_pct, self.limits.takeoff_battery_pct, "take off", self.name)
        self._run(
            lambda: self.link.takeoff(start), self.limits.takeoff_timeout_s, f"take off to cell {start}"
        )
        self._cell = start
        self._check_altitude(start)

    def move(self, action: int) -> Cell:
        self._refuse_if_grounded("move")
        if self._cell is None:
            raise SafetyViolation(f"{self.name}: move before take-off; nothing sent")
        target = geofence(self.grid, self._cell, action, self.name)
        status = self.link.status()
        if not status.connected:
            self._fail(SafetyViolation(f"{self.name}: lost contact with the drone before moving to {target}"))
        try:
            check_battery(status.battery_pct, self.limits.land_battery_pct, "keep flying", self.name)
        except SafetyViolation as e:
            self._fail(e)
        what = f"move {ACTIONS[int(action)]} to cell {target}"
        cell = self._run(lambda: self.link.move(action), self.limits.command_timeout_s, what)
        if cell != target:
            self._fail(SafetyViolation(f"{self.name}: {what} ended at cell {cell}"))
        self._cell = cell
        self._check_altitude(cell)
        return cell

    def capture(self, rng: np.random.Generator) -> Picture:
        self._refuse_if_grounded("capture")
        return self._run(lambda: self.link.capture(rng), self.limits.command_timeout_s, "capture")

    def land(self) -> None:
        run_with_deadline(self.link.land, self.limits.land_timeout_s, f"{self.name}: land")
        self._cell = None

    def status(self) -> LinkStatus:
        return self.link.status()

    def close(self) -> None:
        try:
            if _maybe_flying(self.link):
                self.land()
        finally:
            self.link.close()

    # -- internals

    def _refuse_if_grounded(self, doing: str) -> None:
        if self.grounded is not None:
            raise SafetyViolation(f"{self.name} is grounded ({self.grounded}); refusing to {doing}")

    def _run(self, fn: Callable[[], T], timeout_s: float, what: str, land_on_error: bool = True) -> T:
        try:
            return run_with_deadline(fn, timeout_s, f"{self.name}: {what}")
        except KeyboardInterrupt:
            # flight_guard lands every drone at once; landing this one first would delay the rest.
            self.grounded = f"interrupted during {what}"
            raise
        except Exception as e:
            if land_on_error:
                self._ground_and_land(e, f"{what} failed")
            raise

    def _fail(self, error: SafetyViolation) -> None:
        self._ground_and_land(error, str(error))
        raise error

    def _ground_and_land(self, error: BaseException, reason: str) -> None:
        self.grounded = reason
        try:
            self.land()
        except Exception as land_error:
            error.add_note(f"{self.name}: landing after the failure failed too: {land_error}")
        else:
            error.add_note(f"{self.name}: landed")

    def _check_altitude(self, cell: Cell) -> None:
        link = self.link
        if not isinstance(link, KnowsAltitude):
            return
        measured = link.measured_altitude_m()
        if measured is None:
            return
        expected = self._altitude_of(cell) if self._altitude_of is not None else None
        try:
            check_altitude_reading(measured, expected, self.limits, self.name)
        except SafetyViolation as e:
            self._fail(e)


# ----------------------------------------------------------------------------- every drone


def _maybe_flying(link: DroneLink) -> bool:
    """Whether ``link`` may be airborne: flying, or out of contact (then nobody knows)."""
    try:
        status = link.status()
    except Exception:
        return True
    return status.flying or not status.connected


def _links(links: Iterable[DroneLink] | Mapping[str, DroneLink]) -> list[DroneLink]:
    return list(links.values()) if isinstance(links, Mapping) else list(links)


_LANDS_AT_ONCE = frozenset({"sim", "replay"})
"""Link kinds whose ``land`` returns at once (no drone to wait for): landed in the caller's
thread, without a thread each (a training run lands its simulated drones every episode)."""


def _lands_at_once(link: DroneLink) -> bool:
    """Whether ``link`` lands at once: a simulated or replayed drone of this process. One
    flown by a remote agent (``remote``: ``dmarl serve``'s links) waits for its agent's
    answers, whatever its kind: it lands in its own thread, as a real drone does."""
    return getattr(link, "kind", "") in _LANDS_AT_ONCE and not getattr(link, "remote", False)


def land_all(
    links: Iterable[DroneLink] | Mapping[str, DroneLink],
    timeout_s: float = 120.0,
    stops: list[KeyboardInterrupt] | None = None,
) -> dict[str, str | None]:
    """Land every drone that may be airborne, all at once (one thread each).

    Returns, per drone name, None when it is down (or was never up) and the error message
    when landing failed or did not finish within ``timeout_s``. Never raises for a link.
    A Ctrl-C or SIGTERM while it lands is raised, or, with ``stops`` given, appended there
    and the outcome returned, every landing it cut short named as not confirmed.
    """
    every = _links(links)
    errors: dict[int, str] = {}
    done: dict[int, threading.Event] = {}
    try:
        _land_each(every, timeout_s, errors, done)
    except KeyboardInterrupt as e:
        if stops is None:
            raise
        stops.append(e)
        for i in range(len(every)):
            if i not in done or not done[i].is_set():
                errors.setdefault(i, _cut_short(e))
                done.setdefault(i, threading.Event()).set()
    outcome: dict[str, str | None] = {}
    for i, link in enumerate(every):
        unfinished = i in done and not done[i].is_set()
        message = f"landing did not finish within {timeout_s:g} s" if unfinished else errors.get(i)
        name = link.name if link.name not in outcome else f"{link.name}#{i}"
        outcome[name] = message
    return outcome


def _cut_short(stop: KeyboardInterrupt) -> str:
    return f"landing not confirmed: {stop_reason(stop)} again while the drones landed"


def _land_each(
    every: list[DroneLink], timeout_s: float, errors: dict[int, str], done: dict[int, threading.Event]
) -> None:
    """land_all's landings: ``done[i]`` is set once drone ``i`` is down (or was never up).
    Each drone's status is asked in its own landing, so one that does not answer (a hung
    remote agent) delays no other drone's landing."""
    todo = list(range(len(every)))
    done.update({i: threading.Event() for i in todo})

    def land(i: int) -> None:
        try:
            if _maybe_flying(every[i]):
                every[i].land()
        except Exception as e:
            errors[i] = f"{type(e).__name__}: {e}"
        except KeyboardInterrupt as e:  # in a landing run in the caller's thread
            errors[i] = _cut_short(e)
            raise
        finally:
            done[i].set()

    for i in todo:
        if _lands_at_once(every[i]):
            land(i)  # a simulated or replayed drone lands without waiting for anything
        else:
            threading.Thread(target=land, args=(i,), daemon=True, name=f"dmarl land {every[i].name}").start()
    deadline = time.monotonic() + timeout_s
    for i in todo:
        # Event.wait is interruptible: a second Ctrl-C leaves the landings running in their threads.
        done[i].wait(max(0.0, deadline - time.monotonic()))


@contextmanager
def flight_guard(links: Iterable[DroneLink] | Mapping[str, DroneLink]) -> Iterator[None]:
    """Land every drone on Ctrl-C, on any exception, and when the block ends.

    The exception is re-raised with a note per drone whose landing failed. On a normal exit a
    failed landing raises LinkError. Use it in the main thread (where Ctrl-C arrives).
    """
    try:
        yield
    except BaseException as e:
        failed = {name: msg for name, msg in land_all(links).items() if msg}
        for name, msg in failed.items():
            e.add_note(f"flight_guard: landing {name} failed: {msg}")
        if not failed:
            e.add_note("flight_guard: every drone is down")
        raise
    failed = {name: msg for name, msg in land_all(links).items() if msg}
    if failed:
        raise LinkError(
            "landing failed after the mission: " + "; ".join(f"{n}: {m}" for n, m in failed.items())
        )
