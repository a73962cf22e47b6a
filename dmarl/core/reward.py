"""The paper's reward as a pure function, with its parts.

For a move into cell (i, j) whose visit count before the move is v:

    r = 1                      if v == 0
    r = min(1, |N| / |E|)      if 0 < v <= max_visit
    r = -1                     if v > max_visit

N are the picture's new descriptors, E the "existing" ones. The paper prints max{1, ...},
which contradicts its own statement that r is clipped to [-1, 1]; dmarl reads it as min.
|E| is ambiguous in the paper; both readings are supported (RewardConfig.existing):
'picture' (default): |E| = the picture's own descriptor count, so the revisit reward is the
share of the picture that is new; 'database': |E| = descriptors already in the mission
database before the picture (the literal wording; it shrinks as the mission goes on).
An illegal move (leaving the grid) earns RewardConfig.illegal_penalty and no picture.
Imports: stdlib and dmarl.config only.
"""

from __future__ import annotations

from dataclasses import dataclass

from dmarl.config import RewardConfig

CASES = ("first", "revisit", "overvisit", "illegal")


@dataclass(frozen=True)
class RewardParts:
    reward: float
    """The reward, in [-1, 1]."""
    case: str
    """Which branch applied: first, revisit, overvisit, illegal."""
    visits_before: int
    """Visit count of the target cell before the move."""
    n_new: int
    """|N|: new descriptors in the picture."""
    n_existing: int
    """|E| under the configured reading."""


def existing_count(cfg: RewardConfig, n_descriptors: int, database_size: int) -> int:
    """|E| under the configured reading."""
    return n_descriptors if cfg.existing == "picture" else database_size


def reward(cfg: RewardConfig, visits_before: int, n_new: int, n_existing: int) -> RewardParts:
    """The reward for a legal move into a cell visited ``visits_before`` times."""
    if visits_before < 0 or n_new < 0 or n_existing < 0:
        raise ValueError("counts must be non-negative")
    if visits_before == 0:
        r, case = 1.0, "first"
    elif visits_before <= cfg.max_visit:
        # |E| = 0 with new features: everything is new (ratio taken as 1); nothing new: 0.
        ratio = (n_new / n_existing) if n_existing > 0 else (1.0 if n_new > 0 else 0.0)
        r, case = min(1.0, ratio), "revisit"
    else:
        r, case = -1.0, "overvisit"
    return RewardParts(max(-1.0, min(1.0, r)), case, visits_before, n_new, n_existing)


def illegal(cfg: RewardConfig, visits_before: int) -> RewardParts:
    """The reward of a move that would leave the grid (the drone stays)."""
    return RewardParts(max(-1.0, min(1.0, cfg.illegal_penalty)), "illegal", visits_before, 0, 0)


def grid_reward(visits_before: int, max_visit: int) -> float:
    """The pretraining reward of the paper's first stage, which depends on visits only:
    1 for a new cell, 0 for a revisit up to max_visit, -1 beyond."""
    if visits_before == 0:
        return 1.0
    return 0.0 if visits_before <= max_visit else -1.0
