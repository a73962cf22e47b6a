"""Rewards of a move, as pure functions with their parts.

Two objectives (``RewardConfig.objective``). For a legal move into cell (i, j) whose visit
count before the move is v, with a picture holding N new descriptors:

'features' (default)::

    r = |N| / n_ref - step_cost      if v == 0          (n_ref = episode.n_features)
    r = -step_cost                   if 0 < v <= max_visit
    r = -1                           if v > max_visit

A first visit earns the share of a full picture's worth of features that is new, a revisit
earns nothing, every move costs ``step_cost``: delaying coverage or re-photographing never
pays, and a feature-poor cell is worth less than a rich one (docs/learning.md has the
measurements behind this choice).

'paper' (the source paper)::

    r = 1                      if v == 0
    r = min(1, |N| / |E|)      if 0 < v <= max_visit
    r = -1                     if v > max_visit

E are the "existing" descriptors. The paper prints max{1, ...}, which contradicts its own
statement that r is clipped to [-1, 1]; dmarl reads it as min. |E| is ambiguous in the
paper; both readings are supported (RewardConfig.existing): 'picture' (default): |E| = the
picture's own descriptor count, so the revisit reward is the share of the picture that is
new; 'database': |E| = descriptors already in the mission database before the picture (the
literal wording; it shrinks as the mission goes on). A revisit whose jittered picture shows
new features earns up to ~0.3 this way, so a policy that dithers before entering its last
cell out-earns the shortest covering path: that is why it is not the default.

Both: a move that would leave the grid earns ``illegal_penalty`` and takes no picture; so
does a move into a no-fly cell (case 'no_fly'). Imports: stdlib and dmarl.config only.
"""

from __future__ import annotations

from dataclasses import dataclass

from dmarl.config import RewardConfig

CASES = ("first", "revisit", "overvisit", "illegal", "no_fly")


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
    """The denominator of the feature term: |E| under the configured reading ('paper'), or
    n_ref = episode.n_features ('features')."""


def existing_count(cfg: RewardConfig, n_descriptors: int, database_size: int) -> int:
    """|E| under the configured reading."""
    return n_descriptors if cfg.existing == "picture" else database_size


def move_reward(
    cfg: RewardConfig, visits_before: int, n_new: int, n_descriptors: int, database_size: int, n_ref: int
) -> RewardParts:
    """The reward of a legal move that took a picture, under the configured objective.

    ``n_new`` of the picture's ``n_descriptors`` were new to a database that held
    ``database_size`` before it; ``n_ref`` is a full picture's worth (episode.n_features).
    """
    if cfg.objective == "features":
        return features_reward(cfg, visits_before, n_new, n_ref)
    return reward(cfg, visits_before, n_new, existing_count(cfg, n_descriptors, database_size))


def features_reward(cfg: RewardConfig, visits_before: int, n_new: int, n_ref: int) -> RewardParts:
    """The 'features' objective: new share of a full picture on a first visit, minus the step cost."""
    if visits_before < 0 or n_new < 0 or n_ref < 1:
        raise ValueError("counts must be non-negative and n_ref positive")
    if visits_before == 0:
        r, case = min(1.0, n_new / n_ref) - cfg.step_cost, "first"
    elif visits_before <= cfg.max_visit:
        r, case = -cfg.step_cost, "revisit"
    else:
        r, case = -1.0, "overvisit"
    return RewardParts(max(-1.0, min(1.0, r)), case, visits_before, n_new, n_ref)


def reward(cfg: RewardConfig, visits_before: int, n_new: int, n_existing: int) -> RewardParts:
    """The paper's reward for a legal move into a cell visited ``visits_before`` times."""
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


def illegal(cfg: RewardConfig, visits_before: int, case: str = "illegal") -> RewardParts:
    """The reward of a refused move: off the grid ('illegal') or into a no-fly cell
    ('no_fly'); the drone stays and takes no picture."""
    if case not in ("illegal", "no_fly"):
        raise ValueError(f"not a refused-move case: {case!r}")
    return RewardParts(max(-1.0, min(1.0, cfg.illegal_penalty)), case, visits_before, 0, 0)


def grid_reward(visits_before: int, max_visit: int) -> float:
    """The pretraining reward of the paper's first stage, which depends on visits only:
    1 for a new cell, 0 for a revisit up to max_visit, -1 beyond."""
    if visits_before == 0:
        return 1.0
    return 0.0 if visits_before <= max_visit else -1.0
