"""The event checks of `dmarl doctor`: one pass over a recording's events, collecting problems.

``EventChecker`` is fed the events in order (``feed``) and, at the end, ``finish``; it adds
each problem to the report under its check's name (``steps``, ``pictures``, ``visits``,
``episodes``, ``time``) and stops as notes (see ``dmarl.replay.doctor`` for the checks and
the policy on stopped missions). Pure: no I/O.

Imports: dmarl.log.events, dmarl.errors (cv2 only through dmarl.features.cv, to decode pictures).
"""

from __future__ import annotations

import collections
from typing import Protocol

from dmarl.errors import DmarlError
from dmarl.log import events as ev
from dmarl.words import counted


class Report(Protocol):
    """Where the checks put what they find (``dmarl.replay.doctor.DoctorReport``)."""

    notes: list[str]
    counts: dict[str, int]

    def add(self, check: str, message: str) -> None: ...


def _where(e: ev.Step | ev.Capture | ev.VisitGrid) -> str:
    return f"episode {e.episode} step {e.step} drone {e.drone}"


class EventChecker:
    """Streams the events once, collecting problems."""

    def __init__(self, report: Report, agents: tuple[str, ...], rows: int, cols: int, decode: bool) -> None:
        self.r = report
        self.agents = agents
        self.rows, self.cols = rows, cols
        self.decode = decode
        self.last_t = -1
        self.first = True
        self.ended: ev.MissionEnd | None = None
        self.after_end = False
        self.episode: int | None = None
        self.stopped: ev.EpisodeEnd | None = None
        self.episodes_started: list[int] = []
        self.episodes_closed: set[int] = set()
        self.step: dict[str, int] = {}
        self.done: dict[str, bool] = {}
        self.started: dict[str, bool] = {}
        self.want_picture: dict[tuple[str, int, int], ev.Step] = {}
        self.pictures: set[tuple[str, int, int]] = set()
        self.visits: set[tuple[str, int, int]] = set()
        self.want_visits: set[tuple[str, int, int]] = set()
        self.total = collections.Counter[str]()

    def feed(self, e: ev.Event) -> None:
        r = self.r
        self.total[type(e).__name__] += 1
        if e.t_ns < self.last_t:
            r.add(
                "time",
                f"{type(e).__name__} at t_ns={e.t_ns} follows t_ns={self.last_t}: log time went backwards",
            )
        self.last_t = max(self.last_t, e.t_ns)
        if self.first and not isinstance(e, ev.MissionStart):
            r.add("episodes", f"the first event is {type(e).__name__}, expected MissionStart")
        self.first = False
        if self.ended is not None and not self.after_end:
            self.after_end = True
            r.add(
                "episodes", f"{type(e).__name__} after MissionEnd: expected MissionEnd to be the last event"
            )
        if isinstance(e, ev.EpisodeStart):
            self._episode_start(e)
        elif isinstance(e, ev.Step):
            self._step(e)
        elif isinstance(e, ev.Capture):
            self._capture(e)
        elif isinstance(e, ev.VisitGrid):
            self._visit(e)
        elif isinstance(e, ev.EpisodeEnd):
            self._episode_end(e)
        elif isinstance(e, ev.MissionEnd):
            self.ended = e
        elif isinstance(e, ev.Fault):
            r.notes.append(f"fault at t_ns={e.t_ns} ({e.drone or 'mission'}): {e.kind}: {e.message}")

    def _episode_start(self, e: ev.EpisodeStart) -> None:
        if self.stopped is not None:
            self.r.add(
                "episodes",
                f"episode {e.episode} starts after episode {self.stopped.episode} was stopped "
                f"({self.stopped.reason}): a stopped episode is the last one",
            )
        want = len(self.episodes_started)
        if e.episode != want:
            self.r.add("episodes", f"episode {e.episode} starts where episode {want} was expected")
        if self.episode is not None and self.episode not in self.episodes_closed:
            self.r.add(
                "episodes", f"episode {self.episode} has no EpisodeEnd before episode {e.episode} starts"
            )
        self.episode = e.episode
        self.episodes_started.append(e.episode)
        if len(e.cells) != 2 * len(self.agents):
            self.r.add(
                "episodes",
                f"episode {e.episode}: {counted(len(e.cells) // 2, 'start cell')} for "
                f"{counted(len(self.agents), 'drone')}",
            )
        self.step = {a: 0 for a in self.agents}
        self.done = {a: False for a in self.agents}
        self.started = {a: False for a in self.agents}

    def _known(self, e: ev.Step | ev.Capture | ev.VisitGrid) -> bool:
        if e.drone not in self.agents:
            self.r.add(
                "steps",
                f"{_where(e)}: {type(e).__name__} of a drone not in the mission ({', '.join(self.agents)})",
            )
            return False
        if self.episode is None or e.episode != self.episode:
            self.r.add(
                "steps", f"{_where(e)}: {type(e).__name__} outside its episode (open episode: {self.episode})"
            )
            return False
        return True

    def _step(self, s: ev.Step) -> None:
        if not self._known(s):
            return
        if not self.started[s.drone]:
            self.r.add("steps", f"{_where(s)}: step before the drone's start picture (step 0)")
            self.started[s.drone] = True
        if self.done[s.drone]:
            self.r.add(
                "steps", f"{_where(s)}: step after the drone's episode ended (terminated or truncated)"
            )
        want = self.step[s.drone] + 1
        if s.step != want:
            self.r.add(
                "steps", f"{_where(s)}: step {s.step} follows step {self.step[s.drone]}, expected step {want}"
            )
        self.step[s.drone] = s.step
        self.done[s.drone] = s.terminated or s.truncated
        key = (s.drone, s.episode, s.step)
        self.want_visits.add(key)
        if s.picture:
            self.want_picture[key] = s

    def _capture(self, c: ev.Capture) -> None:
        if not self._known(c):
            return
        key = (c.drone, c.episode, c.step)
        if key in self.pictures:
            self.r.add("pictures", f"{_where(c)}: a second picture for the same step")
        self.pictures.add(key)
        if c.step == 0:
            if self.started[c.drone]:
                self.r.add("steps", f"{_where(c)}: a start picture after the drone's first step or picture")
            self.started[c.drone] = True
            self.want_visits.add(key)
        else:
            s = self.want_picture.pop(key, None)
            if s is None:
                self.r.add("pictures", f"{_where(c)}: a Capture with no Step that took a picture")
            elif s.n_descriptors != c.n:
                self.r.add(
                    "pictures",
                    f"{_where(c)}: the Step counts {counted(s.n_descriptors, 'descriptor')}, "
                    f"the Capture has {c.n}",
                )
        n = len(c.descriptors)
        if not (len(c.keypoints) == len(c.new_mask) == n):
            self.r.add(
                "pictures",
                f"{_where(c)}: {counted(len(c.keypoints), 'keypoint')}, {counted(n, 'descriptor')}, "
                f"{counted(len(c.new_mask), 'novelty flag')}: expected one each per feature",
            )
        if self.decode:
            from dmarl.features import cv

            try:
                img = cv.decode_jpeg(c.jpeg)
            except DmarlError as exc:
                self.r.add("pictures", f"{_where(c)}: the picture does not decode ({exc})")
            else:
                if img.shape[:2] != (c.height, c.width):
                    self.r.add(
                        "pictures",
                        f"{_where(c)}: the JPEG is {img.shape[1]}x{img.shape[0]}, "
                        f"the Capture says {c.width}x{c.height}",
                    )

    def _visit(self, g: ev.VisitGrid) -> None:
        if not self._known(g):
            return
        self.visits.add((g.drone, g.episode, g.step))
        if (g.rows, g.cols) != (self.rows, self.cols):
            self.r.add(
                "visits",
                f"{_where(g)}: a {g.rows}x{g.cols} visit grid, the mission's grid is {self.rows}x{self.cols}",
            )

    def _episode_end(self, e: ev.EpisodeEnd) -> None:
        if e.episode != self.episode:
            self.r.add("episodes", f"EpisodeEnd of episode {e.episode} while episode {self.episode} is open")
        elif e.episode in self.episodes_closed:
            self.r.add("episodes", f"episode {e.episode} ends twice")
        self.episodes_closed.add(e.episode)
        if tuple(e.drones) != self.agents:
            self.r.add(
                "episodes",
                f"EpisodeEnd of episode {e.episode} lists drones {e.drones}, the mission's are {self.agents}",
            )
        for d, n in zip(e.drones, e.lengths, strict=False):
            if d in self.step and self.step[d] != n:
                self.r.add(
                    "episodes",
                    f"EpisodeEnd of episode {e.episode}: {d} took {_steps(self.step[d])}, it says {n}",
                )
        if e.reason:
            self.stopped = e
            self.r.notes.append(
                f"episode {e.episode} was stopped ({e.reason}) after {_steps(max(e.lengths, default=0))}: "
                "its EpisodeEnd holds the totals of the steps recorded"
            )
            return
        running = [d for d in self.agents if d in self.done and not self.done[d]]
        if running and e.episode == self.episode:
            self.r.add(
                "episodes",
                f"EpisodeEnd of episode {e.episode} closes it as ended, but the last step of "
                f"{', '.join(running)} neither terminated nor truncated (a stopped episode names its reason)",
            )

    def finish(self, complete_file: bool) -> None:
        r = self.r
        for (d, ep, step), _ in sorted(self.want_picture.items()):
            r.add(
                "pictures",
                f"episode {ep} step {step} drone {d}: the Step took a picture but there is no Capture",
            )
        for d, ep, step in sorted(self.want_visits - self.visits):
            r.add("visits", f"episode {ep} step {step} drone {d}: no visit grid")
        open_eps = [e for e in self.episodes_started if e not in self.episodes_closed]
        for e in open_eps:
            r.add("episodes", f"episode {e} was never closed (no EpisodeEnd)")
        if self.total["MissionStart"] == 0:
            r.add("episodes", "no MissionStart event")
        if self.ended is None:
            r.add(
                "episodes",
                "no MissionEnd event: the mission did not finish" + ("" if complete_file else " (crashed)"),
            )
        else:
            if self.ended.status != "completed":
                end = self.ended
                r.notes.append(
                    f"the mission stopped ({end.status}) and was closed: "
                    f"{counted(end.episodes, 'episode')}, {counted(end.steps, 'step')}, "
                    f"{counted(end.pictures, 'picture')}"
                )
            elif self.stopped is not None:
                r.add(
                    "episodes",
                    f"MissionEnd says completed, but episode {self.stopped.episode} was stopped "
                    f"({self.stopped.reason})",
                )
            for name, got, want in (
                ("episode", self.ended.episodes, len(self.episodes_closed)),
                ("step", self.ended.steps, self.total["Step"]),
                ("picture", self.ended.pictures, self.total["Capture"]),
            ):
                if got != want:
                    r.add("episodes", f"MissionEnd counts {counted(got, name)}, the recording holds {want}")
        r.counts.update({k: v for k, v in self.total.items()})


def _steps(n: int) -> str:
    return counted(n, "step")


__all__ = ["EventChecker", "Report"]
