from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from dmarl.config import RewardConfig
from dmarl.core import grid
from dmarl.core import reward as rw


@given(st.integers(1, 6), st.integers(1, 6), st.data())
def test_legal_mask_is_exactly_the_moves_that_stay_inside(rows: int, cols: int, data: st.DataObject) -> None:
    r = data.draw(st.integers(0, rows - 1))
    c = data.draw(st.integers(0, cols - 1))
    mask = grid.legal_mask((r, c), rows, cols)
    for a in range(grid.N_ACTIONS):
        assert mask[a] == grid.inside(grid.move((r, c), a), rows, cols)


def test_action_directions() -> None:
    assert grid.move((1, 1), grid.LEFT) == (1, 0)
    assert grid.move((1, 1), grid.RIGHT) == (1, 2)
    assert grid.move((1, 1), grid.UP) == (0, 1)
    assert grid.move((1, 1), grid.DOWN) == (2, 1)


@pytest.mark.parametrize(("rows", "cols"), [(2, 3), (3, 3), (5, 5), (1, 4), (4, 1)])
@pytest.mark.parametrize("corner", ["tl", "tr", "bl", "br"])
def test_sweep_covers_every_cell_in_cells_minus_one_legal_moves(rows: int, cols: int, corner: str) -> None:
    start = ({"t": 0, "b": rows - 1}[corner[0]], {"l": 0, "r": cols - 1}[corner[1]])
    cell, seen = start, {start}
    for _ in range(rows * cols - 1):
        nxt = grid.move(cell, grid.sweep_action(cell, rows, cols, start))
        assert grid.inside(nxt, rows, cols)
        cell = nxt
        seen.add(cell)
    assert len(seen) == rows * cols


def test_observation_encoding() -> None:
    visits = np.array([[0, 1, 2], [11, 30, 0]], dtype=np.int64)
    obs = grid.encode_observation((1, 2), visits, max_visit=10)
    assert obs.shape == (12,) and obs.dtype == np.float32
    assert grid.decode_cell(obs, 2, 3) == (1, 2)
    assert obs[:6].sum() == 1.0
    np.testing.assert_allclose(obs[6:], [0, 1 / 11, 2 / 11, 1, 1, 0], rtol=1e-6)


CFG = RewardConfig(max_visit=10)


def test_reward_cases() -> None:
    assert rw.reward(CFG, 0, 0, 500) == rw.RewardParts(1.0, "first", 0, 0, 500)
    assert rw.reward(CFG, 3, 100, 400).reward == 0.25
    assert rw.reward(CFG, 10, 100, 400).case == "revisit"  # v <= max_visit
    assert rw.reward(CFG, 11, 400, 400) == rw.RewardParts(-1.0, "overvisit", 11, 400, 400)
    # the min reading: more new than existing is clipped to 1, never above
    assert rw.reward(CFG, 2, 900, 100).reward == 1.0
    assert rw.reward(CFG, 2, 0, 0).reward == 0.0
    assert rw.reward(CFG, 2, 5, 0).reward == 1.0
    assert rw.illegal(CFG, 4) == rw.RewardParts(-1.0, "illegal", 4, 0, 0)


def test_both_readings_of_existing() -> None:
    assert rw.existing_count(RewardConfig(existing="picture"), 500, 12000) == 500
    assert rw.existing_count(RewardConfig(existing="database"), 500, 12000) == 12000


@given(st.integers(0, 50), st.integers(0, 5000), st.integers(0, 5000), st.integers(1, 20))
def test_reward_is_bounded(v: int, n_new: int, n_exist: int, max_visit: int) -> None:
    parts = rw.reward(RewardConfig(max_visit=max_visit), v, n_new, n_exist)
    assert -1.0 <= parts.reward <= 1.0
    assert parts.case in rw.CASES


def test_negative_counts_are_a_bug() -> None:
    with pytest.raises(ValueError):
        rw.reward(CFG, -1, 0, 0)


@given(st.integers(1, 5), st.integers(1, 5), st.data())
def test_legal_mask_with_no_fly_cells_refuses_exactly_the_moves_into_them(
    rows: int, cols: int, data: st.DataObject
) -> None:
    cells = [(r, c) for r in range(rows) for c in range(cols)]
    blocked = frozenset(data.draw(st.sets(st.sampled_from(cells))))
    cell = data.draw(st.sampled_from(cells))
    mask = grid.legal_mask(cell, rows, cols, blocked)
    for a in range(grid.N_ACTIONS):
        nxt = grid.move(cell, a)
        assert mask[a] == (grid.inside(nxt, rows, cols) and nxt not in blocked)


def test_coverage_counts_only_the_cells_a_drone_may_enter() -> None:
    visits = np.array([[1, 0], [2, 0]])
    assert grid.coverage(visits) == 0.5
    assert grid.coverage(visits, frozenset({(0, 1)})) == pytest.approx(2 / 3)
    assert not grid.covered(visits, frozenset({(0, 1)}))
    assert grid.covered(visits, frozenset({(0, 1), (1, 1)}))


def test_features_objective_cases() -> None:
    cfg = RewardConfig(objective="features", step_cost=0.1, max_visit=3)
    assert rw.features_reward(cfg, 0, 250, 500) == rw.RewardParts(0.4, "first", 0, 250, 500)
    assert rw.features_reward(cfg, 0, 0, 500).reward == pytest.approx(-0.1)  # a featureless first visit
    assert rw.features_reward(cfg, 2, 400, 500) == rw.RewardParts(-0.1, "revisit", 2, 400, 500)
    assert rw.features_reward(cfg, 4, 400, 500) == rw.RewardParts(-1.0, "overvisit", 4, 400, 500)
    assert rw.features_reward(cfg, 0, 900, 500).reward == pytest.approx(0.9)  # share capped at 1


def test_move_reward_follows_the_objective() -> None:
    paper = RewardConfig(objective="paper", existing="database")
    assert rw.move_reward(paper, 1, 100, 500, 400, 500) == rw.reward(paper, 1, 100, 400)
    feats = RewardConfig()
    assert rw.move_reward(feats, 0, 100, 300, 9999, 500) == rw.features_reward(feats, 0, 100, 500)
    assert rw.illegal(feats, 2, "no_fly") == rw.RewardParts(-1.0, "no_fly", 2, 0, 0)
    with pytest.raises(ValueError):
        rw.illegal(feats, 2, "first")


@given(st.integers(0, 50), st.integers(0, 5000), st.integers(1, 5000), st.floats(0, 1), st.integers(1, 20))
def test_features_reward_is_bounded_and_revisits_never_pay(
    v: int, n_new: int, n_ref: int, cost: float, max_visit: int
) -> None:
    parts = rw.features_reward(RewardConfig(step_cost=cost, max_visit=max_visit), v, n_new, n_ref)
    assert -1.0 <= parts.reward <= 1.0 and parts.case in rw.CASES
    if v > 0:
        assert parts.reward <= 0.0


def _reached_by_dilation(
    rows: int, cols: int, start: grid.Cell, blocked: frozenset[grid.Cell]
) -> set[grid.Cell]:
    """The cells reachable from ``start``, by growing a mask one 4-neighbour step at a time
    until it stops growing (independent of grid.move)."""
    free = np.ones((rows, cols), bool)
    for r, c in blocked:
        free[r, c] = False
    mask = np.zeros((rows, cols), bool)
    mask[start] = True
    while True:
        grown = mask.copy()
        grown[1:, :] |= mask[:-1, :]
        grown[:-1, :] |= mask[1:, :]
        grown[:, 1:] |= mask[:, :-1]
        grown[:, :-1] |= mask[:, 1:]
        grown &= free
        if (grown == mask).all():
            return {(int(r), int(c)) for r, c in zip(*np.nonzero(mask), strict=True)}
        mask = grown


@given(
    rows=st.integers(1, 4),
    cols=st.integers(1, 4),
    data=st.data(),
)
def test_unreachable_cells_match_a_flood_fill(rows: int, cols: int, data: st.DataObject) -> None:
    cells = [(r, c) for r in range(rows) for c in range(cols)]
    start = data.draw(st.sampled_from(cells))
    blocked = frozenset(data.draw(st.sets(st.sampled_from(cells))) - {start})
    reached = _reached_by_dilation(rows, cols, start, blocked)
    expected = [cell for cell in cells if cell not in reached and cell not in blocked]
    assert grid.unreachable(rows, cols, start, blocked) == expected


def test_a_wall_of_no_fly_cells_cuts_off_the_far_side() -> None:
    wall = frozenset({(0, 1), (1, 1), (2, 1)})
    assert grid.unreachable(3, 3, (0, 0), wall) == [(0, 2), (1, 2), (2, 2)]
    assert grid.unreachable(3, 3, (0, 0), wall - {(2, 1)}) == []
