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
``dmarl.core.grid``: the reference and the naive baseline) and ``VecGridWorld`` (torch
tensors, many episodes stepping at once). Tests hold them equal. Pure: no I/O; random
start cells come from an explicit ``torch.Generator``. Imports: torch, numpy, dmarl.core.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import torch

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
        check(self.max_visit >= 1, "max_visit", "an integer >= 1")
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
    obs: torch.Tensor
    """Observations after the move (n, D)."""
    reward: torch.Tensor
    """Rewards of the move (n,), 0 for episodes already over."""
    done: torch.Tensor
    """True where the episode ended with this move (n,)."""
    illegal: torch.Tensor
    """True where the move was illegal (n,)."""


class VecGridWorld:
    """``n`` episodes of the grid world stepping at once (torch tensors, CPU).

    ``active`` marks the episodes still running; stepping an ended episode changes
    nothing and earns 0.
    """

    def __init__(self, cfg: GridWorldConfig, n: int) -> None:
        self.cfg = cfg.validate()
        self.n = n
        rows, cols, cells = cfg.rows, cfg.cols, cfg.cells
        nxt = torch.empty(cells, grid.N_ACTIONS, dtype=torch.int64)
        legal = torch.empty(cells, grid.N_ACTIONS, dtype=torch.bool)
        for i in range(cells):
            cell = (i // cols, i % cols)
            for a in range(grid.N_ACTIONS):
                m = grid.move(cell, a)
                ok = grid.inside(m, rows, cols)
                legal[i, a] = ok
                nxt[i, a] = m[0] * cols + m[1] if ok else i
        self._next, self._legal = nxt, legal
        self._eye = torch.eye(cells, dtype=torch.float32)
        self._scale = float(cfg.max_visit + 1)
        self._rows = torch.arange(n)
        self.cell = torch.zeros(n, dtype=torch.int64)
        self.visits = torch.zeros(n, cells, dtype=torch.int64)
        self.t = 0
        self.active = torch.ones(n, dtype=torch.bool)

    def reset(self, generator: torch.Generator, starts: torch.Tensor | None = None) -> torch.Tensor:
        """Start every episode (cells from ``starts``, the config, or drawn); the observations."""
        cfg = self.cfg
        fixed = cfg.start_cell()
        if starts is not None:
            self.cell = starts.to(torch.int64).clone()
        elif fixed is not None:
            self.cell = torch.full((self.n,), fixed[0] * cfg.cols + fixed[1], dtype=torch.int64)
        else:
            self.cell = torch.randint(cfg.cells, (self.n,), generator=generator)
        self.visits = torch.zeros(self.n, cfg.cells, dtype=torch.int64)
        self.visits[self._rows, self.cell] = 1
        self.t = 0
        self.active = torch.ones(self.n, dtype=torch.bool)
        return self.observation()

    def observation(self) -> torch.Tensor:
        counts = self.visits.clamp(max=self.cfg.max_visit + 1).to(torch.float32) / self._scale
        return torch.cat([self._eye[self.cell], counts], dim=1)

    def legal_mask(self) -> torch.Tensor:
        """Legal actions of each episode's current cell (n, 4)."""
        return self._legal[self.cell]

    def step(self, actions: torch.Tensor) -> VecStep:
        cfg = self.cfg
        act = self.active
        legal = self._legal[self.cell, actions]
        nxt = self._next[self.cell, actions]  # = current cell where illegal
        before = self.visits[self._rows, nxt]
        reward = torch.where(
            before == 0,
            cfg.new_cell,
            torch.where(before <= cfg.max_visit, cfg.revisit, cfg.overvisit),
        )
        reward = torch.where(legal, reward, cfg.illegal)
        reward = torch.where(act, reward, 0.0).to(torch.float32)
        moved = legal & act
        self.visits[self._rows, nxt] += moved.to(torch.int64)
        self.cell = torch.where(moved, nxt, self.cell)
        self.t += 1
        done = torch.zeros_like(act) if self.t < cfg.max_steps else torch.ones_like(act)
        if cfg.end_when_covered:
            done = done | (self.visits > 0).all(dim=1)
        if cfg.illegal_rule == "terminate":
            done = done | ~legal
        done = done & act
        self.active = act & ~done
        return VecStep(self.observation(), reward, done, ~legal & act)

    def coverage(self) -> torch.Tensor:
        """Share of cells visited per episode (n,)."""
        return (self.visits > 0).to(torch.float32).mean(dim=1)
