"""Pictures of learning: learning curves, pretrained-versus-scratch (the coverage heatmaps
of ``evaluate`` are drawn by :mod:`dmarl.learning.heatmap`, without matplotlib).

Writes PNG files with matplotlib's Agg backend (no display needed); every function takes
plain data (lists, arrays) and the output path and returns the path. The only module of
dmarl.learning that imports matplotlib (lazily, so importing it costs nothing).
Imports: numpy, matplotlib (lazily).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

CurveData = Mapping[str, Sequence[float]]
"""A run's curves: at least 'return_mean' and 'length_mean', one value per update."""


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def smooth(values: Sequence[float] | npt.NDArray[np.float64], window: int) -> npt.NDArray[np.float64]:
    """Trailing moving average (the first points average what exists so far)."""
    v = np.asarray(values, dtype=np.float64)
    if window <= 1 or v.size == 0:
        return v
    c = np.cumsum(np.insert(v, 0, 0.0))
    out = np.empty_like(v)
    for i in range(v.size):
        lo = max(0, i + 1 - window)
        out[i] = (c[i + 1] - c[lo]) / (i + 1 - lo)
    return out


def _window(n: int) -> int:
    return max(1, n // 25)


def _informative(curves: CurveData, key: str) -> bool:
    if key not in curves or len(curves[key]) == 0:
        return False
    v = np.asarray(curves[key], dtype=np.float64)
    if np.all(np.isnan(v)):
        return False
    return not (key == "weight_mean" and np.allclose(v, 1.0))


def _whole_updates(ax: Any) -> None:
    """Ticks of the update axis at whole updates only (there is no update 1.5)."""
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))


_RANGE: dict[str, tuple[float, float]] = {
    "length_mean": (0.0, np.inf),
    "coverage_mean": (0.0, 1.0),
    "illegal_rate": (0.0, 1.0),
    "new_per_picture": (0.0, np.inf),
    "new_features": (0.0, np.inf),
    "weight_mean": (0.0, np.inf),
}
"""The values each curve can take: its axis is not padded past them (a flat illegal-move
rate of 0 was drawn on an axis from -0.04, as if rates could be negative)."""


def bounded_ylim(key: str, lo: float, hi: float) -> tuple[float, float]:
    """Matplotlib's y-limits ``(lo, hi)`` for curve ``key``, cut at the values it can take."""
    floor, ceiling = _RANGE.get(key, (-np.inf, np.inf))
    new_lo, new_hi = max(lo, floor), min(hi, ceiling)
    return (new_lo, new_hi) if new_lo < new_hi else (lo, hi)


def plot_curves(curves: CurveData, path: Path, title: str) -> Path:
    """Return and episode length per update (raw, faint; smoothed, solid), one PNG."""
    plt = _pyplot()
    keys = [("return_mean", "episode return"), ("length_mean", "episode length (moves)")]
    optional = (
        ("coverage_mean", "coverage"),
        ("illegal_rate", "illegal move rate"),
        ("new_per_picture", "new features per picture"),
        ("new_features", "new features per mission episode"),
        ("weight_mean", "mean importance weight"),
    )
    extra = [(k, lbl) for k, lbl in optional if _informative(curves, k)]
    panels = keys + extra
    ncols = len(panels) if len(panels) <= 4 else 3
    nrows = -(-len(panels) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.2 * ncols, 3.2 * nrows + 0.4), squeeze=False)
    flat = list(axes.reshape(-1))
    for ax in flat[len(panels) :]:
        ax.set_visible(False)
    for ax, (key, label) in zip(flat[: len(panels)], panels, strict=True):
        y = np.asarray(curves[key], dtype=np.float64)
        x = np.arange(1, y.size + 1)
        # not clipped, over the frame: a curve on its bound (coverage 1, no illegal move) sits
        # on the axis' edge, where the clip left half a line hidden under the frame's
        ax.plot(x, y, color="C0", alpha=0.3, linewidth=0.8, clip_on=False, zorder=3)
        ax.plot(x, smooth(y, _window(y.size)), color="C0", linewidth=1.8, clip_on=False, zorder=3)
        ax.set_xlabel("update")
        _whole_updates(ax)
        ax.set_ylabel(label)
        ax.set_ylim(*bounded_ylim(key, *ax.get_ylim()))
        ax.grid(True, alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_comparison(
    runs: Mapping[str, CurveData], path: Path, title: str, threshold: float | None = None
) -> Path:
    """The paper's two figures on shared axes: return and length per update, one line per
    run (e.g. 'pretrained', 'from scratch'); an optional horizontal return threshold."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for i, (name, curves) in enumerate(runs.items()):
        for ax, key in zip(axes, ("return_mean", "length_mean"), strict=True):
            y = np.asarray(curves[key], dtype=np.float64)
            x = np.arange(1, y.size + 1)
            ax.plot(x, y, color=f"C{i}", alpha=0.25, linewidth=0.8)
            ax.plot(x, smooth(y, _window(y.size)), color=f"C{i}", linewidth=1.8, label=name)
    if threshold is not None:
        axes[0].axhline(
            threshold, color="grey", linestyle="--", linewidth=1, label=f"threshold {threshold:g}"
        )
    axes[0].set_ylabel("episode return (epi_reward)")
    axes[1].set_ylabel("episode length (epi_len)")
    for ax in axes:
        ax.set_xlabel("update")
        _whole_updates(ax)
        ax.grid(True, alpha=0.3)
        ax.legend()
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def updates_to_reach(values: Sequence[float], threshold: float, window: int = 1) -> int | None:
    """The first update (1-based) whose smoothed value reaches ``threshold``, or None."""
    s = smooth(values, window)
    hits = np.nonzero(s >= threshold)[0]
    return int(hits[0]) + 1 if hits.size else None
