"""The pretraining grid world: the paper's first stage, with a reward of visits only.

A drone moves on an R x C grid; its observation is ``dmarl.core.grid.encode_observation``
(the same encoding the simulator uses, so a pretrained network flies missions as is).
At the start the drone has pictured its start cell (visit count 1). The pretraining
reward (``pretrain_reward``) teaches the three rules the paper lists for this stage:

- stay inside: a move off the grid earns ``illegal`` (-1) and, under the 'stay' rule,
  leaves the drone where it is (no picture, no visit); under 'terminate' it also ends
  the episode;
- don't get stuck: a revisit earns ``revisit`` (a small cost, -0.1 by default, so that
  dithering is never free; the paper's visit-only reward gives 0 here) and a cell
  visited more than ``max_visit`` times before the move earns ``overvisit`` (-1);
- visit every cell: a first visit earns ``new_cell`` (+1); the episode ends when every
  cell is covered (``end_when_covered``) or after ``max_steps`` moves.

Two implementations of the same dynamics: ``GridWorld`` (one episode, plain Python on
``dmarl.core.grid``: the reference and the naive baseline) and ``VecGridWorld`` (numpy
arrays, many episodes stepping at once). Tests hold them equal. Pure: no I/O; random
start cells come from an explicit ``numpy.random.Generator``. Imports: numpy, dmarl.core.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from dmarl.config import MAX_VISIT
from dmarl.core import grid
from dmarl.errors import ConfigError


@dataclass(frozen=True)
class GridWorldConfig:
    """The grid world of pretraining and its visit-only reward."""

    rows: int = 3
    """Grid rows."""
    cols: int = 3
    """Grid columns."""
    max_steps: int = 20
    """Moves per episode before it is truncated."""
    max_visit: int = 10
    """A cell visited more than this many times before the move earns ``overvisit``;
    also the observation's visit-count scale (as RewardConfig.max_visit)."""
    start: tuple[int, int] | None = None
    """Start cell (row, col), negative indices from the end; None = a uniformly random
    cell per episode (the default: the policy learns to cover from anywhere)."""
    illegal_rule: Literal["stay", "terminate"] = "stay"
    """What an illegal move does (as RewardConfig.illegal_rule)."""
    end_when_covered: bool = True
    """End the episode once every cell has been visited."""
    new_cell: float = 1.0
    """Reward of a first visit."""
    revisit: float = -0.1
    """Reward of a revisit of a cell visited at most max_visit times before."""
    overvisit: float = -1.0
    """Reward of a move into a cell visited more than max_visit times before."""
    illegal: float = -1.0
    """Reward of a move that would leave the grid."""

    def validate(self) -> GridWorldConfig:
        def check(ok: bool, key: str, allowed: str) -> None:
            if not ok:
                raise ConfigError(
                    f"bad value for pretraining {key}: {getattr(self, key)!r}; expected {allowed}"
                )

        check(
            self.rows >= 1 and self.cols >= 1 and self.rows * self.cols >= 2, "rows", "a grid of >= 2 cells"
        )
        check(self.max_steps >= 1, "max_steps", "an integer >= 1")
        check(1 <= self.max_visit <= MAX_VISIT, "max_visit", f"an integer 1 .. {MAX_VISIT}")
        if self.start is not None:
            r, c = self.start
            check(
                -self.rows <= r < self.rows and -self.cols <= c < self.cols, "start", "a cell inside the grid"
            )
        check(self.illegal_rule in ("stay", "terminate"), "illegal_rule", "stay, terminate")
        for key in ("new_cell", "revisit", "overvisit", "illegal"):
            check(-1.0 <= float(getattr(self, key)) <= 1.0, key, "a reward in [-1, 1]")
        return self

    @property
    def cells(self) -> int:
        return self.rows * self.cols

    @property
    def obs_dim(self) -> int:
        return grid.observation_size(self.rows, self.cols)

    def start_cell(self) -> grid.Cell | None:
        if self.start is None:
            return None
        return (self.start[0] % self.rows, self.start[1] % self.cols)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def pretrain_reward(cfg: GridWorldConfig, visits_before: int, legal: bool) -> float:
    """The visit-only reward of one move (``visits_before``: the target cell's count)."""
    if not legal:
        return cfg.illegal
    if visits_before == 0:
        return cfg.new_cell
    return cfg.revisit if visits_before <= cfg.max_visit else cfg.overvisit


class GridWorld:
    """One episode of the grid world in plain Python (the reference implementation)."""

    def __init__(self, cfg: GridWorldConfig) -> None:
        self.cfg = cfg.validate()
        self.cell: grid.Cell = (0, 0)
        self.visits = np.zeros((cfg.rows, cfg.cols), dtype=np.int64)
        self.t = 0
        self.done = False

    def reset(self, start: grid.Cell) -> npt.NDArray[np.float32]:
        self.cell, self.t, self.done = start, 0, False
        self.visits[:] = 0
        self.visits[start] = 1
        return self.observation()

    def observation(self) -> npt.NDArray[np.float32]:
        return grid.encode_observation(self.cell, self.visits, self.cfg.max_visit)

    def legal(self) -> tuple[bool, bool, bool, bool]:
        return grid.legal_mask(self.cell, self.cfg.rows, self.cfg.cols)

    def step(self, action: int) -> tuple[npt.NDArray[np.float32], float, bool, bool]:
        """(observation, reward, done, illegal) after one move."""
        assert not self.done, "step after the episode ended"
        cfg = self.cfg
        nxt = grid.move(self.cell, action)
        legal = grid.inside(nxt, cfg.rows, cfg.cols)
        before = int(self.visits[nxt]) if legal else int(self.visits[self.cell])
        r = pretrain_reward(cfg, before, legal)
        if legal:
            self.cell = nxt
            self.visits[nxt] += 1
        self.t += 1
        covered = bool(np.all(self.visits > 0))
        self.done = (
            self.t >= cfg.max_steps
            or (cfg.end_when_covered and covered)
            or (not legal and cfg.illegal_rule == "terminate")
        )
        return self.observation(), r, self.done, not legal


@dataclass
class VecStep:
    obs: npt.NDArray[np.float32]
    """Observations after the move (n, D)."""
    reward: npt.NDArray[np.float32]
    """Rewards of the move (n,), 0 for episodes already over."""
    done: npt.NDArray[np.bool_]
    """True where the episode ended with this move (n,)."""
    illegal: npt.NDArray[np.bool_]
    """True where the move was illegal (n,)."""


_MAX_COUNT_TABLE = 4096
"""The longest count tables a ``VecGridWorld`` builds (episodes of up to about 8,000 moves)."""


class VecGridWorld:
    """``n`` episodes of the grid world stepping at once (numpy arrays).

    ``active`` marks the episodes still running; stepping an ended episode changes
    nothing and earns 0. A step is a dozen table lookups on flat (n,) arrays: numpy does
    each in about a microsecond where torch spends several, and this is the inner loop of
    pretraining. The observation is kept up to date in place (a move changes two one-hot
    entries and one count per episode) and handed out as a copy.
    """

    def __init__(self, cfg: GridWorldConfig, n: int) -> None:
        self.cfg = cfg.validate()
        self.n = n
        rows, cols, cells = cfg.rows, cfg.cols, cfg.cells
        nxt = np.empty((cells, grid.N_ACTIONS), dtype=np.int64)
        legal = np.empty((cells, grid.N_ACTIONS), dtype=bool)
        for i in range(cells):
            cell = (i // cols, i % cols)
            for a in range(grid.N_ACTIONS):
                m = grid.move(cell, a)
                ok = grid.inside(m, rows, cols)
                legal[i, a] = ok
                nxt[i, a] = m[0] * cols + m[1] if ok else i
        self._next, self._legal = nxt.ravel(), legal.ravel()
        # A cell's count never exceeds 1 + ceil(max_steps / 2) (each entry needs a move in, and
        # a move out before the next): tables indexed by every count it can reach let a step
        # look them up without clipping the count first; past _MAX_COUNT_TABLE entries, the
        # tables stop at max_visit + 1 (beyond it the values are the same) and counts are clipped.
        # Either way no entry past the reachable counts is built (a huge max_visit built a
        # table of max_visit + 2 rewards, one Python call each: minutes at 10**9).
        reach = 2 + (cfg.max_steps + 1) // 2
        self._clip = reach > _MAX_COUNT_TABLE
        counts = np.arange(min(cfg.max_visit + 2, reach) if self._clip else reach)
        # reward of a legal move by the target's visits before it
        self._reward = np.array([pretrain_reward(cfg, int(v), True) for v in counts], dtype=np.float32)
        scale = cfg.max_visit + 1
        # the observation's count entries, exactly as grid.encode_observation computes them
        self._count = (np.minimum(counts, scale) / scale).astype(np.float32)
        self._offset = np.arange(n) * cells
        self.cell = np.zeros(n, dtype=np.int64)
        self.visits = np.zeros((n, cells), dtype=np.int64)
        self._visited = np.zeros(n, dtype=np.int64)
        self._obs = np.zeros((n, 2 * cells), dtype=np.float32)
        self.t = 0
        self.active = np.ones(n, dtype=bool)

    def reset(self, rng: np.random.Generator, starts: npt.ArrayLike | None = None) -> npt.NDArray[np.float32]:
        """Start every episode (cells from ``starts``, the config, or drawn); the observations."""
        cfg = self.cfg
        fixed = cfg.start_cell()
        if starts is not None:
            self.cell = np.array(starts, dtype=np.int64).reshape(self.n)
        elif fixed is not None:
            self.cell = np.full(self.n, fixed[0] * cfg.cols + fixed[1], dtype=np.int64)
        else:
            self.cell = rng.integers(cfg.cells, size=self.n)
        self.visits = np.zeros((self.n, cfg.cells), dtype=np.int64)
        self.visits.ravel()[self._offset + self.cell] = 1
        self._visited = np.ones(self.n, dtype=np.int64)
        self._obs = self._encode()
        self.t = 0
        self.active = np.ones(self.n, dtype=bool)
        return self._obs.copy()

    def _encode(self) -> npt.NDArray[np.float32]:
        cells = self.cfg.cells
        obs = np.zeros((self.n, 2 * cells), dtype=np.float32)
        obs.ravel()[self._offset * 2 + self.cell] = 1.0
        obs[:, cells:] = self._count[self._counted(self.visits)]
        return obs

    def observation(self) -> npt.NDArray[np.float32]:
        """``grid.encode_observation`` of every episode, (n, 2 * cells) float32."""
        return self._obs.copy()

    def legal_mask(self) -> npt.NDArray[np.bool_]:
        """Legal actions of each episode's current cell (n, 4)."""
        return self._legal.reshape(-1, grid.N_ACTIONS)[self.cell]

    def _counted(self, count: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
        """``count`` as an index into the count tables."""
        return np.minimum(count, self.cfg.max_visit + 1) if self._clip else count

    def step(self, actions: npt.ArrayLike) -> VecStep:
        cfg = self.cfg
        act = self.active
        k = self.cell * grid.N_ACTIONS + np.asarray(actions, dtype=np.int64)
        legal = self._legal[k]
        nxt = self._next[k]  # = current cell where illegal
        flat = self.visits.ravel()
        at = self._offset + nxt
        before = flat[at]
        reward = np.where(legal, self._reward[self._counted(before)], np.float32(cfg.illegal))
        reward = np.where(act, reward, np.float32(0.0))
        moved = legal & act
        flat[at] = before + moved
        self._visited += moved & (before == 0)
        target = np.where(moved, nxt, self.cell)
        obs = self._obs.ravel()
        row = self._offset * 2
        obs[row + self.cell] = 0.0
        at_obs = row + target
        obs[at_obs] = 1.0
        obs[at_obs + cfg.cells] = self._count[self._counted(flat[self._offset + target])]
        self.cell = target
        self.t += 1
        if self.t >= cfg.max_steps:
            done = act.copy()
        else:
            done = self._visited == cfg.cells if cfg.end_when_covered else np.zeros(self.n, dtype=bool)
            if cfg.illegal_rule == "terminate":
                done |= ~legal
            done &= act
        self.active = act & ~done
        return VecStep(self._obs.copy(), reward, done, ~legal & act)

    def coverage(self) -> npt.NDArray[np.float64]:
        """Share of cells visited per episode (n,)."""
        out: npt.NDArray[np.float64] = (self.visits > 0).mean(axis=1)
        return out
