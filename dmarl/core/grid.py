"""Grid dynamics: moves, legality, visit counts and the observation encoding (pure).

The state of one drone is its current cell and the visit count of every cell of its face
(the paper's state). Imports: numpy only.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

N_ACTIONS = 4
LEFT, RIGHT, UP, DOWN = 0, 1, 2, 3
# (d_row, d_col) per action; row 0 is the top row, col 0 the left-most column.
MOVES: tuple[tuple[int, int], ...] = ((0, -1), (0, 1), (-1, 0), (1, 0))

Cell = tuple[int, int]


def move(cell: Cell, action: int) -> Cell:
    """The cell one move away (possibly outside the grid)."""
    dr, dc = MOVES[action]
    return (cell[0] + dr, cell[1] + dc)


def inside(cell: Cell, rows: int, cols: int) -> bool:
    return 0 <= cell[0] < rows and 0 <= cell[1] < cols


def legal_mask(
    cell: Cell, rows: int, cols: int, blocked: frozenset[Cell] = frozenset()
) -> tuple[bool, bool, bool, bool]:
    """Which of Left, Right, Up, Down keep the drone inside the grid and out of ``blocked``
    (no-fly) cells."""
    r, c = cell
    inside_ = (c > 0, c < cols - 1, r > 0, r < rows - 1)
    if not blocked:
        return inside_
    ok = [inside_[a] and move(cell, a) not in blocked for a in range(N_ACTIONS)]
    return (ok[0], ok[1], ok[2], ok[3])


def encode_observation(
    cell: Cell, visits: npt.NDArray[np.int64], max_visit: int, blocked: frozenset[Cell] = frozenset()
) -> npt.NDArray[np.float32]:
    """The policy input: one-hot current cell, then visit counts scaled to [0, 1].

    A count is divided by ``max_visit + 1`` and clipped at 1, so "visited more than
    max_visit times" (the -1 reward case) is still distinguishable from max_visit. A no-fly
    cell reads 1 (used up: nothing to gain there). Length ``2 * rows * cols``.
    """
    rows, cols = visits.shape
    obs = np.zeros(2 * rows * cols, dtype=np.float32)
    obs[cell[0] * cols + cell[1]] = 1.0
    obs[rows * cols :] = np.minimum(visits.reshape(-1), max_visit + 1) / (max_visit + 1)
    for r, c in blocked:
        obs[rows * cols + r * cols + c] = 1.0
    return obs


def observation_size(rows: int, cols: int) -> int:
    return 2 * rows * cols


def decode_cell(obs: npt.NDArray[np.float32], rows: int, cols: int) -> Cell:
    """The current cell of an encoded observation."""
    i = int(np.argmax(obs[: rows * cols]))
    return (i // cols, i % cols)


def unreachable(rows: int, cols: int, start: Cell, blocked: frozenset[Cell] = frozenset()) -> list[Cell]:
    """The cells, neither blocked nor ``start``, that no sequence of moves from ``start``
    reaches (no-fly cells walling them off), in row-major order."""
    seen = {start}
    todo = [start]
    while todo:
        cell = todo.pop()
        for action in range(N_ACTIONS):
            nxt = move(cell, action)
            if inside(nxt, rows, cols) and nxt not in blocked and nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return [(r, c) for r in range(rows) for c in range(cols) if (r, c) not in seen and (r, c) not in blocked]


def coverage(visits: npt.NDArray[np.int64], blocked: frozenset[Cell] = frozenset()) -> float:
    """Share of the cells outside ``blocked`` visited at least once."""
    if not blocked:
        return float(np.count_nonzero(visits)) / visits.size
    seen = sum(1 for (r, c), v in np.ndenumerate(visits) if v > 0 and (r, c) not in blocked)
    return seen / (visits.size - len(blocked))


def covered(visits: npt.NDArray[np.int64], blocked: frozenset[Cell] = frozenset()) -> bool:
    """Every cell outside ``blocked`` visited at least once."""
    if not blocked:
        return bool(np.all(visits > 0))
    return all(v > 0 or (r, c) in blocked for (r, c), v in np.ndenumerate(visits))


def sweep_action(cell: Cell, rows: int, cols: int, start: Cell) -> int:
    """Boustrophedon over the face: move along the row, away from the start's row end,
    then one row toward the far side, and back.

    Rows are taken in order from the start row toward the opposite edge; in each row the
    drone moves toward the end opposite the one it entered. Once the last row is done it
    keeps moving away from the walls (it stays legal).
    """
    r, c = cell
    row_step = -1 if start[0] == rows - 1 else 1
    start_dir = 1 if start[1] == 0 else -1
    k = (r - start[0]) * row_step  # how many rows swept so far
    direction = start_dir if k % 2 == 0 else -start_dir
    nc = c + direction
    if 0 <= nc < cols:
        return RIGHT if direction > 0 else LEFT
    nr = r + row_step
    if 0 <= nr < rows:
        return UP if row_step < 0 else DOWN
    # Sweep finished: go back the way we came (always legal in a grid of >= 2 cells).
    if 0 <= c - direction < cols:
        return LEFT if direction > 0 else RIGHT
    return DOWN if row_step < 0 else UP
