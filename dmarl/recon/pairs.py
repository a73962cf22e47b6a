"""Which pictures to match: pair selection from recorded positions or capture order.

Pure numpy, no I/O. Matching cost is proportional to the number of pairs, so exhaustive
pairing grows with the square of the number of pictures; spatial and sequential pairing keep
it linear. All functions return sorted, duplicate-free ``(i, j)`` index pairs with ``i < j``.
Imports: numpy.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

Pairs = list[tuple[int, int]]


def exhaustive_pairs(n: int) -> Pairs:
    """Every pair of ``n`` pictures (n (n - 1) / 2 pairs)."""
    return [(i, j) for i in range(n) for j in range(i + 1, n)]


def spatial_pairs(
    centers: npt.ArrayLike,
    axes: npt.ArrayLike,
    neighbors: int,
    max_angle_deg: float = 180.0,
) -> Pairs:
    """Each picture paired with its ``neighbors`` nearest camera centres.

    ``centers`` (N, 3) are the recorded camera centres, ``axes`` (N, 3) the optical axes
    (camera +Z in the world). Candidates whose axes differ by more than ``max_angle_deg``
    are skipped before the nearest are taken: cameras looking away from each other share
    no features. A pair is kept when either picture chose the other, so the result is
    symmetric; its size is at most ``N * neighbors``.
    """
    c = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    a = np.asarray(axes, dtype=np.float64).reshape(-1, 3)
    n = len(c)
    if n < 2 or neighbors < 1:
        return []
    a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    d2 = ((c[:, None, :] - c[None, :, :]) ** 2).sum(-1)
    cos = np.clip(a @ a.T, -1.0, 1.0)
    too_wide = cos < np.cos(np.radians(max_angle_deg)) - 1e-12
    d2[too_wide] = np.inf
    np.fill_diagonal(d2, np.inf)
    out: set[tuple[int, int]] = set()
    k = min(neighbors, n - 1)
    # stable argsort: ties (identical positions, revisits) resolve by index
    order = np.argsort(d2, axis=1, kind="stable")[:, :k]
    for i in range(n):
        for j in order[i]:
            if np.isfinite(d2[i, j]):
                out.add((min(i, int(j)), max(i, int(j))))
    return sorted(out)


def sequential_pairs(groups: Sequence[str], times: Sequence[int], overlap: int) -> Pairs:
    """Each picture paired with the next ``overlap`` pictures of its group in time order.

    ``groups`` names the sequence of each picture (the drone that took it), ``times`` its
    capture time; ties keep input order. At most ``N * overlap`` pairs.
    """
    if len(groups) != len(times):
        raise ValueError("groups and times must have the same length")
    out: set[tuple[int, int]] = set()
    by_group: dict[str, list[int]] = {}
    for idx, g in enumerate(groups):
        by_group.setdefault(g, []).append(idx)
    for members in by_group.values():
        seq = sorted(members, key=lambda i: (times[i], i))
        for p, i in enumerate(seq):
            for j in seq[p + 1 : p + 1 + overlap]:
                out.add((min(i, j), max(i, j)))
    return sorted(out)
