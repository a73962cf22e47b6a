"""Helpers the benchmark scripts share (run as ``python tools/bench_*.py``: this folder is
then on ``sys.path``)."""

from __future__ import annotations

import time


def machine_reference_ms() -> float:
    """Milliseconds of a fixed pure-Python loop (``sum(range(10**6))``, best of 5): a yardstick
    for comparing figures taken on different machines (or on one shared machine on
    different days: it has read 26-55 ms on this project's 2-core machines)."""
    best = float("inf")
    for _ in range(5):
        t = time.perf_counter()
        sum(range(10**6))
        best = min(best, time.perf_counter() - t)
    return 1000 * best
