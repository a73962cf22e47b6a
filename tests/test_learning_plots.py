"""The learning-curve picture every training command writes next to its checkpoint."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from dmarl.learning.plots import plot_curves


def _curves(n: int) -> dict[str, list[float]]:
    return {
        "return_mean": [3.0 + 0.1 * i for i in range(n)],
        "length_mean": [8.0] * n,
        "coverage_mean": [1.0] * n,
        "illegal_rate": [0.0] * n,
        "new_per_picture": [300.0] * n,
        "weight_mean": [1.0] * n,
        "new_features": [5411.0 - i for i in range(n)],
    }


def _drawn(curves: dict[str, list[float]], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """The visible panels of the figure ``plot_curves`` saves."""
    from matplotlib.figure import Figure

    saved: list[Figure] = []
    real = Figure.savefig

    def keep(self: Figure, *args: Any, **kwargs: Any) -> None:
        saved.append(self)
        real(self, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", keep)
    plot_curves(curves, tmp_path / "run.png", "t")
    assert (tmp_path / "run.png").is_file() and len(saved) == 1
    return [ax for ax in saved[0].axes if ax.get_visible()]


def test_update_axis_ticks_whole_updates(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`dmarl train --updates 3` drew its curves with ticks at updates 1.5 and 2.5."""
    panels = _drawn(_curves(3), tmp_path, monkeypatch)
    assert len(panels) >= 4  # return, length, coverage, illegal moves at least
    for ax in panels:
        ticks = [t for t in ax.get_xticks() if ax.get_xlim()[0] <= t <= ax.get_xlim()[1]]
        assert ticks and all(float(t).is_integer() for t in ticks), (ax.get_ylabel(), ticks)


def test_new_features_per_mission_episode_drawn(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """docs/learning.md lists new features per mission episode among the PNG's curves, and
    `dmarl train` prints its first -> last; the picture had no panel for it."""
    labels = [ax.get_ylabel() for ax in _drawn(_curves(5), tmp_path, monkeypatch)]
    assert "new features per mission episode" in labels
    curves = _curves(5)
    curves["new_features"] = [float("nan")] * 5  # pretraining: no pictures, no panel
    labels = [ax.get_ylabel() for ax in _drawn(curves, tmp_path, monkeypatch)]
    assert "new features per mission episode" not in labels


def test_axes_stay_within_what_a_curve_can_take(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A flat illegal-move rate of 0 was drawn on an axis from -0.04, a flat coverage of 1 up
    to 1.05: rates and counts are never negative, coverage and rates never above 1."""
    limits = {ax.get_ylabel(): ax.get_ylim() for ax in _drawn(_curves(4), tmp_path, monkeypatch)}
    assert limits["illegal move rate"][0] == 0.0 and limits["illegal move rate"][1] > 0.0
    assert limits["coverage"][1] == 1.0 and limits["coverage"][0] < 1.0
    assert limits["new features per picture"][0] > 0.0  # flat at 300: padded, nowhere near 0
    assert limits["episode return"][0] < 3.0  # a return can be negative: left as drawn
    curves = _curves(4)
    curves["return_mean"] = [0.0] * 4
    limits = {ax.get_ylabel(): ax.get_ylim() for ax in _drawn(curves, tmp_path, monkeypatch)}
    assert limits["episode return"][0] < 0.0


def test_a_curve_on_its_bound_is_drawn_over_the_frame(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A coverage of 1 throughout (every run that covers its grid) or no illegal move at all
    lay on the axis' edge, and the clip hid half the line under the frame: a reviewer saw no
    curve. The lines are drawn unclipped, above the frame."""
    for ax in _drawn(_curves(4), tmp_path, monkeypatch):
        lines = ax.get_lines()
        assert lines and all(not line.get_clip_on() for line in lines), ax.get_ylabel()
        assert all(line.get_zorder() > spine.get_zorder() for line in lines for spine in ax.spines.values())
