"""Event-sourced mission state: the derived state of a mission as a pure fold over its events.

A recording holds events, not state. :class:`MissionFold` rebuilds the state step by step
from them, exactly as the mission controller built it: per-drone cell, visit counts, step
counter and return, and the mission-wide descriptor database (each picture's logged
descriptors are checked against it and inserted, so ``n_new`` is recomputed, not trusted).
From that state it recomputes every step's reward with :func:`dmarl.core.reward.reward` and
every derived field the recorder wrote (observation, legality, cell after the move, visit
counts, termination, episode totals), and records each disagreement with the logged value as
a :class:`Divergence` naming the episode, step, drone and field.

The same fold under another :class:`~dmarl.config.RewardConfig` (``reward_cfg``, with
``check=False``) is the what-if of :mod:`dmarl.replay.whatif`: the drones fly the logged
path, the rewards follow the other config.

Ordering facts the fold relies on (they are how :mod:`dmarl.mission` writes events): a
``Step`` with ``picture=True`` is followed by the ``Capture`` of the same drone, episode and
step before anything else of that drone; within a mission step drones appear in
``MissionStart.agents`` order, which is the order their pictures met the database.

No I/O, clock or randomness. Imports: numpy, dmarl.config, dmarl.core, dmarl.features (novelty, views),
dmarl.log.events.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from dmarl.config import MissionConfig, RewardConfig
from dmarl.core import grid
from dmarl.core import reward as rw
from dmarl.core.grid import Cell
from dmarl.features.novelty import DescriptorDatabase
from dmarl.features.views import ViewIndex
from dmarl.log import events as ev

I64 = npt.NDArray[np.int64]

PROB_SUM_TOLERANCE = 1e-6
"""How far logged action probabilities may sum from 1 (they are float64 of a softmax)."""


@dataclass(frozen=True)
class Divergence:
    """A logged value that the replay does not reproduce."""

    episode: int
    """Episode index (-1 for mission-wide problems)."""
    step: int
    """Step within the episode (0 = the start picture; -1 when not tied to a step)."""
    drone: str
    """Drone name ('' for mission-wide problems)."""
    field: str
    """The field that differs (e.g. ``reward``, ``new_mask``, ``action_probs``, ``descriptors``)."""
    logged: str
    """The logged value, short form."""
    recomputed: str
    """What the replay computed instead, short form."""
    event: str
    """Type of the event holding the field (``Step``, ``Capture``, ``EpisodeEnd``, ...)."""

    def __str__(self) -> str:
        where = f"episode {self.episode} step {self.step}"
        if self.drone:
            where += f" drone {self.drone}"
        return f"{where}: {self.event}.{self.field} logged {self.logged}, recomputed {self.recomputed}"

    def to_dict(self) -> dict[str, Any]:
        return {
            "episode": self.episode,
            "step": self.step,
            "drone": self.drone,
            "field": self.field,
            "event": self.event,
            "logged": self.logged,
            "recomputed": self.recomputed,
        }


def short(value: Any, limit: int = 60) -> str:
    """A short printable form of a logged or recomputed value."""
    if isinstance(value, np.ndarray):
        text = f"array{value.shape} {np.array2string(value.reshape(-1)[:6], separator=',')}"
    elif isinstance(value, float):
        text = repr(value)
    elif isinstance(value, tuple):
        text = "(" + ", ".join(short(v, limit) for v in value) + ")"
    else:
        text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


@dataclass
class DroneState:
    """What the fold knows about one drone in the current episode."""

    cell: Cell
    visits: I64
    step: int = 0
    ret_logged: float = 0.0
    """Sum of the logged rewards."""
    ret: float = 0.0
    """Sum of the recomputed rewards."""
    pictures: int = 0
    new_features: int = 0
    illegal: int = 0
    done: bool = False
    blocked: frozenset[Cell] = frozenset()
    """The drone's no-fly cells."""


@dataclass(frozen=True)
class StepOutcome:
    """One folded ``Step`` (with its picture, if it took one)."""

    step: ev.Step
    capture: ev.Capture | None
    mission_step: int
    """Index on the mission-wide step timeline (monotone across episodes)."""
    parts: rw.RewardParts
    """The recomputed reward and its parts."""
    new_mask: npt.NDArray[np.bool_] | None
    """Recomputed novelty of the picture's descriptors (None without a picture)."""
    database_size: int
    """Descriptors in the mission database after the step."""
    ret_logged: float
    """The drone's return so far from the logged rewards."""
    ret: float
    """The drone's return so far from the recomputed rewards."""
    visits: I64
    """The drone's visit counts after the step (a copy)."""


@dataclass(frozen=True)
class DroneTotals:
    return_logged: float
    return_recomputed: float
    steps: int
    pictures: int
    new_features: int
    illegal: int
    coverage: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "return_logged": self.return_logged,
            "return": self.return_recomputed,
            "steps": self.steps,
            "pictures": self.pictures,
            "new_features": self.new_features,
            "illegal": self.illegal,
            "coverage": self.coverage,
        }


@dataclass(frozen=True)
class EpisodeTotals:
    episode: int
    drones: dict[str, DroneTotals]
    database_size: int
    closed: bool
    """An EpisodeEnd event closed the episode."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "episode": self.episode,
            "database_size": self.database_size,
            "closed": self.closed,
            "drones": {d: t.to_dict() for d, t in self.drones.items()},
        }


@dataclass
class _Pending:
    step: ev.Step
    mission_step: int


class MissionFold:
    """Folds a recording's events, in order, into mission state.

    ``apply(event)`` returns the steps it completed (a picture-taking ``Step`` completes when
    its ``Capture`` arrives); ``finish()`` flushes the rest. ``divergences`` lists, in event
    order, every logged value the fold did not reproduce (only when ``check`` is true).
    """

    def __init__(
        self, cfg: MissionConfig, reward_cfg: RewardConfig | None = None, check: bool = True
    ) -> None:
        self.cfg = cfg
        self.reward_cfg = reward_cfg if reward_cfg is not None else cfg.reward
        self.check = check
        self.rows, self.cols = cfg.grid.rows, cfg.grid.cols
        self.agents: tuple[str, ...] = cfg.agents
        self.database = DescriptorDatabase(self.reward_cfg.hamming_threshold)
        self.drones: dict[str, DroneState] = {}
        self.episode = -1
        self.divergences: list[Divergence] = []
        self.episodes: list[EpisodeTotals] = []
        self.mission_step = -1
        """Current position on the mission-wide step timeline."""
        self.events = 0
        self._base = 0
        self._pending: dict[str, _Pending] = {}
        self._pictures = 0
        self._views: ViewIndex | None = None
        self._view_of: Callable[[ev.Capture], int | None] | None = None

    def use_known_views(self, index: ViewIndex, view_of: Callable[[ev.Capture], int | None]) -> None:
        """Judge novelty through the match tables of ``index`` (exact: tested against the
        brute-force definition) for every picture ``view_of`` names a view of; the database
        checks that the picture's descriptors are exactly that view's, and scans any other
        picture. Call it before the first episode (later, it applies from the next one)."""
        if index.threshold != self.reward_cfg.hamming_threshold:
            return
        self._views, self._view_of = index, view_of
        if len(self.database) == 0:
            self.database = DescriptorDatabase(self.reward_cfg.hamming_threshold, views=index)

    # -- public -------------------------------------------------------------------------

    @property
    def database_size(self) -> int:
        return len(self.database)

    def apply(self, event: ev.Event) -> list[StepOutcome]:
        """Fold one event; the steps it completed."""
        self.events += 1
        out: list[StepOutcome] = []
        drone = getattr(event, "drone", None)
        if isinstance(event, ev.Capture):
            pend = self._pending.pop(event.drone, None)
            if pend is not None and (pend.step.episode, pend.step.step) == (event.episode, event.step):
                out.append(self._finish_step(pend, event))
                return out
            if pend is not None:
                out.append(self._finish_step(pend, None))
            self._start_capture(event)
            return out
        if isinstance(drone, str) and drone in self._pending:
            out.append(self._finish_step(self._pending.pop(drone), None))
        elif not isinstance(drone, str) or isinstance(event, ev.Fault):
            out.extend(self._flush())
        if isinstance(event, ev.MissionStart):
            self._mission_start(event)
        elif isinstance(event, ev.EpisodeStart):
            self._episode_start(event)
        elif isinstance(event, ev.Step):
            out.extend(self._step(event))
        elif isinstance(event, ev.VisitGrid):
            self._visit_grid(event)
        elif isinstance(event, ev.EpisodeEnd):
            self._episode_end(event)
        return out

    def run(self, events: Iterable[ev.Event]) -> list[StepOutcome]:
        """Fold every event; all completed steps."""
        out: list[StepOutcome] = []
        for e in events:
            out.extend(self.apply(e))
        out.extend(self.finish())
        return out

    def finish(self) -> list[StepOutcome]:
        """Flush steps still waiting for a picture and close an open episode."""
        out = self._flush()
        if self.episode >= 0 and (not self.episodes or self.episodes[-1].episode != self.episode):
            self.episodes.append(self._totals(closed=False))
        return out

    def timeline_step(self, step: int) -> int:
        """Position on the mission-wide step timeline of ``step`` of the current episode."""
        return self._base + step

    def observation(self, drone: str) -> npt.NDArray[np.float32]:
        """The observation the policy sees for ``drone`` now (the recording's max_visit)."""
        st = self.drones[drone]
        return grid.encode_observation(st.cell, st.visits, self.cfg.reward.max_visit, st.blocked)

    # -- internals ----------------------------------------------------------------------

    def _diverge(
        self, episode: int, step: int, drone: str, name: str, logged: Any, got: Any, event: str
    ) -> None:
        if self.check:
            self.divergences.append(Divergence(episode, step, drone, name, short(logged), short(got), event))

    def _compare(self, e: ev.Step | ev.Capture | ev.VisitGrid, name: str, logged: Any, got: Any) -> bool:
        same = bool(np.array_equal(logged, got)) if isinstance(logged, np.ndarray) else logged == got
        if not same:
            self._diverge(e.episode, e.step, e.drone, name, logged, got, type(e).__name__)
        return same

    def _flush(self) -> list[StepOutcome]:
        out = [self._finish_step(p, None) for p in self._pending.values()]
        self._pending.clear()
        return out

    def _mission_start(self, e: ev.MissionStart) -> None:
        if tuple(e.agents) != self.agents:
            self._diverge(-1, -1, "", "agents", e.agents, self.agents, "MissionStart")

    def _episode_start(self, e: ev.EpisodeStart) -> None:
        if self.episode >= 0 and (not self.episodes or self.episodes[-1].episode != self.episode):
            self.episodes.append(self._totals(closed=False))
        if e.episode != self.episode + 1:
            self._diverge(e.episode, 0, "", "episode", e.episode, self.episode + 1, "EpisodeStart")
        self.episode = e.episode
        self._base = self.mission_step + 1
        self.mission_step = self._base
        self.database = DescriptorDatabase(self.reward_cfg.hamming_threshold, views=self._views)
        self._pictures = 0
        starts = {d.name: d.start_cell(self.cfg.grid) for d in self.cfg.drones}
        cells = [(e.cells[i], e.cells[i + 1]) for i in range(0, len(e.cells), 2)]
        if cells != [starts[a] for a in self.agents]:
            self._diverge(
                e.episode, 0, "", "cells", tuple(cells), tuple(starts[a] for a in self.agents), "EpisodeStart"
            )
        blocked = {d.name: d.no_fly_cells(self.cfg.grid) for d in self.cfg.drones}
        self.drones = {
            a: DroneState(
                cell=starts[a], visits=np.zeros((self.rows, self.cols), dtype=np.int64), blocked=blocked[a]
            )
            for a in self.agents
        }

    def _state(self, e: ev.Step | ev.Capture | ev.VisitGrid) -> DroneState | None:
        st = self.drones.get(e.drone)
        if st is None:
            self._diverge(
                e.episode, e.step, e.drone, "drone", e.drone, "a drone of an open episode", type(e).__name__
            )
        elif e.episode != self.episode:
            self._diverge(e.episode, e.step, e.drone, "episode", e.episode, self.episode, type(e).__name__)
        return st

    def _check_novelty(self, c: ev.Capture) -> npt.NDArray[np.bool_]:
        view = self._view_of(c) if self._view_of is not None else None
        mask = np.asarray(
            self.database.check_and_add(np.asarray(c.descriptors, dtype=np.uint8), view), dtype=np.bool_
        )
        if self.reward_cfg.hamming_threshold == self.cfg.reward.hamming_threshold:
            self._compare(c, "new_mask", c.new_mask, mask)
        self._pictures += 1
        return mask

    def _start_capture(self, c: ev.Capture) -> None:
        """The start picture of an episode (step 0): novelty, then the start cell is visited."""
        st = self._state(c)
        if st is None:
            return
        if c.step != 0 or st.step != 0 or st.pictures != 0:
            self._diverge(c.episode, c.step, c.drone, "step", c.step, "a Step before this Capture", "Capture")
        self._compare(c, "cell", (c.row, c.col), st.cell)
        mask = self._check_novelty(c)
        st.visits[st.cell] += 1
        st.pictures += 1
        st.new_features += int(mask.sum())

    def _step(self, s: ev.Step) -> list[StepOutcome]:
        st = self._state(s)
        if st is None:
            return []
        if st.done:
            self._diverge(
                s.episode, s.step, s.drone, "step", s.step, "no step: the drone's episode had ended", "Step"
            )
        self._compare(s, "step", s.step, st.step + 1)
        st.step = s.step
        self.mission_step = max(self.mission_step, self._base + s.step)
        self._compare(s, "cell_before", s.cell_before, st.cell)
        self._compare(
            s, "observation", np.asarray(s.observation, dtype=np.float32), self.observation(s.drone)
        )
        legal = grid.legal_mask(st.cell, self.rows, self.cols, st.blocked)
        self._compare(s, "legal_mask", s.legal_mask, legal)
        self._check_probs(s)
        ok = 0 <= s.action < grid.N_ACTIONS and legal[s.action]
        self._compare(s, "illegal", s.illegal, not ok)
        self._compare(s, "picture", s.picture, ok)
        pend = _Pending(s, self.mission_step)
        if s.picture:
            self._pending[s.drone] = pend
            return []
        return [self._finish_step(pend, None)]

    def _check_probs(self, s: ev.Step) -> None:
        p = s.action_probs
        if len(p) != grid.N_ACTIONS or any(not math.isfinite(x) or x < 0 for x in p):
            self._compare(s, "action_probs", p, f"{grid.N_ACTIONS} probabilities >= 0")
            return
        if abs(sum(p) - 1.0) > PROB_SUM_TOLERANCE:
            self._compare(s, "action_probs", p, "probabilities summing to 1")
        elif 0 <= s.action < grid.N_ACTIONS and p[s.action] <= 0:
            self._compare(s, "action", s.action, "an action of non-zero probability")

    def _finish_step(self, pend: _Pending, cap: ev.Capture | None) -> StepOutcome:
        s = pend.step
        st = self.drones.get(s.drone)
        assert st is not None  # _step only leaves steps of known drones pending
        rcfg = self.reward_cfg
        mask: npt.NDArray[np.bool_] | None = None
        if s.illegal or not (0 <= s.action < grid.N_ACTIONS):
            blocked_move = 0 <= s.action < grid.N_ACTIONS and grid.move(st.cell, s.action) in st.blocked
            parts = rw.illegal(rcfg, int(st.visits[st.cell]), "no_fly" if blocked_move else "illegal")
            after = st.cell
        else:
            after = grid.move(st.cell, s.action)
            before = int(st.visits[after])
            if cap is None:
                if s.picture:
                    self._diverge(
                        s.episode, s.step, s.drone, "picture", True, "no Capture event for the step", "Step"
                    )
                parts = rw.RewardParts(s.reward, s.reward_case, before, s.n_new, s.n_existing)
            else:
                self._compare(cap, "cell", (cap.row, cap.col), after)
                db_before = len(self.database)
                mask = self._check_novelty(cap)
                n_new = int(mask.sum())
                parts = rw.move_reward(rcfg, before, n_new, cap.n, db_before, self.cfg.episode.n_features)
                st.pictures += 1
                st.new_features += n_new
                self._compare(s, "n_descriptors", s.n_descriptors, cap.n)
            st.visits[after] += 1
        self._compare(s, "cell_after", s.cell_after, after)
        if rcfg == self.cfg.reward:
            self._compare(s, "visits_before", s.visits_before, parts.visits_before)
            self._compare(s, "n_new", s.n_new, parts.n_new)
            self._compare(s, "n_existing", s.n_existing, parts.n_existing)
            self._compare(s, "reward_case", s.reward_case, parts.case)
            self._compare(s, "reward", s.reward, parts.reward)
        st.cell = after
        st.illegal += int(s.illegal)
        st.ret_logged += s.reward
        st.ret += parts.reward
        terminated = (s.illegal and self.cfg.reward.illegal_rule == "terminate") or (
            self.cfg.episode.end_when_covered and grid.covered(st.visits, st.blocked)
        )
        budget = self.cfg.episode.max_pictures
        truncated = not terminated and (
            s.step >= self.cfg.episode.max_steps or (budget > 0 and st.pictures >= budget)
        )
        self._compare(s, "terminated", s.terminated, terminated)
        self._compare(s, "truncated", s.truncated, truncated)
        st.done = st.done or s.terminated or s.truncated
        return StepOutcome(
            step=s,
            capture=cap,
            mission_step=pend.mission_step,
            parts=parts,
            new_mask=mask,
            database_size=len(self.database),
            ret_logged=st.ret_logged,
            ret=st.ret,
            visits=st.visits.copy(),
        )

    def _visit_grid(self, g: ev.VisitGrid) -> None:
        st = self._state(g)
        if st is None:
            return
        self._compare(g, "rows/cols", (g.rows, g.cols), (self.rows, self.cols))
        if (g.rows, g.cols) == (self.rows, self.cols):
            self._compare(g, "counts", g.counts, tuple(int(v) for v in st.visits.reshape(-1)))

    def _totals(self, closed: bool) -> EpisodeTotals:
        drones = {
            a: DroneTotals(
                return_logged=st.ret_logged,
                return_recomputed=st.ret,
                steps=st.step,
                pictures=st.pictures,
                new_features=st.new_features,
                illegal=st.illegal,
                coverage=grid.coverage(st.visits, st.blocked),
            )
            for a, st in self.drones.items()
        }
        return EpisodeTotals(self.episode, drones, len(self.database), closed)

    def _episode_end(self, e: ev.EpisodeEnd) -> None:
        def diverge(name: str, logged: Any, got: Any, drone: str = "") -> None:
            if logged != got:
                self._diverge(e.episode, -1, drone, name, logged, got, "EpisodeEnd")

        if e.episode != self.episode:
            diverge("episode", e.episode, self.episode)
            return
        totals = self._totals(closed=True)
        self.episodes.append(totals)
        diverge("drones", e.drones, tuple(totals.drones))
        for i, d in enumerate(e.drones):
            t = totals.drones.get(d)
            if t is None or i >= len(e.returns):
                continue
            diverge("returns", e.returns[i], t.return_recomputed, d)
            diverge("lengths", e.lengths[i], t.steps, d)
            diverge("coverage", e.coverage[i], t.coverage, d)
        diverge("pictures", e.pictures, self._pictures)
        diverge("database_size", e.database_size, len(self.database))


def fold_events(
    cfg: MissionConfig, events: Iterable[ev.Event], reward_cfg: RewardConfig | None = None, check: bool = True
) -> tuple[MissionFold, list[StepOutcome]]:
    """Fold a whole event stream; the fold (state, divergences, episode totals) and its steps."""
    fold = MissionFold(cfg, reward_cfg=reward_cfg, check=check)
    steps = fold.run(events)
    return fold, steps


def returns_table(episodes: Sequence[EpisodeTotals]) -> dict[tuple[int, str], float]:
    """Recomputed return per (episode, drone)."""
    return {(e.episode, d): t.return_recomputed for e in episodes for d, t in e.drones.items()}


__all__ = [
    "Divergence",
    "DroneState",
    "DroneTotals",
    "EpisodeTotals",
    "MissionFold",
    "StepOutcome",
    "fold_events",
    "returns_table",
    "short",
]
