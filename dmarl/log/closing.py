"""Closing a stopped mission: the EpisodeEnd and MissionEnd that the recorded events imply.

A mission stopped mid-episode (Ctrl-C, SIGTERM, a lost drone, or a kill found by
``recover``) must still end as a file whose totals are true. ``Tally`` folds the events as
they are recorded and says, at any point, what the open episode's ``EpisodeEnd`` and the
mission's ``MissionEnd`` are: per drone the return (the logged rewards summed in order), the
length (its steps) and the coverage (the share of the cells it may enter that its latest
visit grid counts: its no-fly cells, from the config in MissionStart, are left out), the
pictures of the episode, and the descriptors the episode's database holds (each picture's new
ones). These are the values the controller itself writes at the end of an episode and that
``dmarl replay --verify`` recomputes, so a closed stopped episode verifies.

Pure: no I/O. Imports: numpy, dmarl.config, dmarl.core.grid, dmarl.log.events, dmarl.errors.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from dmarl.config import from_recorded_dict
from dmarl.core import grid
from dmarl.errors import ConfigError
from dmarl.log import events as ev


@dataclass
class _Open:
    episode: int
    returns: dict[str, float]
    lengths: dict[str, int]
    coverage: dict[str, float]
    pictures: int = 0
    database_size: int = 0


@dataclass
class Tally:
    """What the events fed so far add up to (feed every event written, in order)."""

    agents: tuple[str, ...] = ()
    episodes_closed: int = 0
    steps: int = 0
    pictures: int = 0
    last_t_ns: int = 0
    ended: ev.MissionEnd | None = None
    """The MissionEnd fed, if any."""
    stopped_episode: int | None = None
    """The episode an EpisodeEnd with a reason closed (a stop), if any."""
    _open: _Open | None = field(default=None, repr=False)
    _no_fly: dict[str, frozenset[tuple[int, int]]] | None = field(default_factory=dict, repr=False)
    _config_json: str = field(default="", repr=False)

    @property
    def open_episode(self) -> int | None:
        """Index of the episode started and not yet closed, if any."""
        return None if self._open is None else self._open.episode

    def feed(self, e: ev.Event) -> None:
        self.last_t_ns = max(self.last_t_ns, e.t_ns)
        o = self._open
        if isinstance(e, ev.MissionStart):
            self.agents = tuple(e.agents)
            self._config_json = e.config_json
            self._no_fly = None  # parsed on the first VisitGrid (an unrecorded mission has none)
        elif isinstance(e, ev.EpisodeStart):
            zero = dict.fromkeys(self.agents, 0.0)
            self._open = _Open(e.episode, dict(zero), dict.fromkeys(self.agents, 0), dict(zero))
        elif isinstance(e, ev.Step):
            self.steps += 1
            if o is not None and e.drone in o.returns:
                o.returns[e.drone] += e.reward
                o.lengths[e.drone] = e.step
        elif isinstance(e, ev.Capture):
            self.pictures += 1
            if o is not None:
                o.pictures += 1
                o.database_size += int(e.new_mask.sum())
        elif isinstance(e, ev.VisitGrid):
            if o is not None and e.drone in o.coverage:
                visits = np.asarray(e.counts, dtype=np.int64).reshape(e.rows, e.cols)
                if self._no_fly is None:
                    self._no_fly = _no_fly_cells(self._config_json)
                o.coverage[e.drone] = grid.coverage(visits, self._no_fly.get(e.drone, frozenset()))
        elif isinstance(e, ev.EpisodeEnd):
            self.episodes_closed += 1
            self._open = None
            if e.reason:
                self.stopped_episode = e.episode
        elif isinstance(e, ev.MissionEnd):
            self.ended = e

    def close_episode(self, reason: str, t_ns: int | None = None) -> ev.EpisodeEnd | None:
        """The EpisodeEnd of the open episode, stopped for ``reason`` (None when none is open).

        ``reason`` '' means the episode ran to its end. Feed the result to close it here too.
        """
        o = self._open
        if o is None:
            return None
        return ev.EpisodeEnd(
            t_ns=max(self.last_t_ns, t_ns or 0),
            episode=o.episode,
            drones=self.agents,
            returns=tuple(o.returns[a] for a in self.agents),
            lengths=tuple(o.lengths[a] for a in self.agents),
            coverage=tuple(o.coverage[a] for a in self.agents),
            pictures=o.pictures,
            database_size=o.database_size,
            reason=reason,
        )

    def mission_end(self, status: str, t_ns: int | None = None) -> ev.MissionEnd:
        """The MissionEnd of everything fed (close the open episode first)."""
        return ev.MissionEnd(
            t_ns=max(self.last_t_ns, t_ns or 0),
            status=status,
            episodes=self.episodes_closed,
            steps=self.steps,
            pictures=self.pictures,
        )


def _no_fly_cells(config_json: str) -> dict[str, frozenset[tuple[int, int]]]:
    """Each drone's no-fly cells, from a recorded config (none when it does not parse)."""
    try:
        cfg = from_recorded_dict(json.loads(config_json))
    except (ValueError, TypeError, AttributeError, KeyError, ConfigError):
        return {}
    return {d.name: d.no_fly_cells(cfg.grid) for d in cfg.drones}


__all__ = ["Tally"]
