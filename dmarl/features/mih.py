"""Exact Hamming range search by multi-index hashing (pure computation, no I/O).

Norouzi, Punjani and Fleet, "Fast exact search in Hamming space with multi-index hashing"
(TPAMI 2014). The 256 bits of a descriptor are cut into ``m`` disjoint substrings of ``b``
bits (the first ``m * b`` bits of the descriptor read as one big-endian number, byte 0's
high bit first; bits left over are not hashed). If ``d(q, x) <= T``, the substring distances
add up to at most ``T``; were every one of them ``> r``, they would add up to at least
``m * (r + 1)``. So with ``m * (r + 1) > T`` at least one substring of ``x`` lies within
``r`` bits of the same substring of ``q``, and ``x`` sits in one of the buckets the query
probes in that substring's table (every ``b``-bit key within ``r`` bits of the query's).
Every candidate is then compared in full, four 64-bit popcounts, so the answer is the
brute-force answer: a query is "seen" only with a stored descriptor within ``T``, and no
stored descriptor within ``T`` is missed.

A table holds the descriptors themselves in bucket order with the bucket offsets (CSR):
``m`` copies of the rows (14 x 32 bytes a row at ``T = 40``), so that a candidate is read
where its bucket starts, with no dependent load of a row id first (twice as fast on this
project's machines). :class:`MultiIndex` is immutable once built. A query whose buckets
hold more than ``max_candidates`` rows (descriptors from a crowded part of the space) stops
early and is reported unsettled, for the caller to scan: a skewed database costs at most
that bound plus the scan.

The kernels are compiled with numba on first use (``cache=True``: compiled once per
machine, then loaded from numba's cache); :func:`available` says whether numba imports.

Imports: numpy; numba (imported on first use).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from itertools import combinations
from math import comb
from typing import Any

import numpy as np
import numpy.typing as npt

U8 = npt.NDArray[np.uint8]
BoolArray = npt.NDArray[np.bool_]

BITS = 256
WORDS = BITS // 64
_MAX_KEY_BITS = 20
"""At most 2^20 buckets a table (4 MB of offsets)."""
_MIN_KEY_BITS = 10
_MAX_RADIUS = 3
# Costs in ns measured on this project's 2-core Xeon (numba 0.68, faiss 1.16): a probe is
# a cache miss into the offsets, a candidate a popcount of four words read in sequence, a
# scanned row one pair of faiss's blocked SIMD kernel.
_NS_PROBE = 20.0
_NS_CANDIDATE = 10.0
_NS_SCAN_ROW = 3.8
_MIN_GAIN = 3.0
"""Hashing is used only where it is predicted this many times cheaper than the scan."""


@dataclass(frozen=True)
class Costs:
    """What a query costs on a machine, in ns: a probe into a table's offsets, a candidate
    compared in full, and a stored row in a scan (per query). The defaults were measured on
    this project's 2-core Xeon; another CPU can differ by 10x in the scan alone (an AMD EPYC
    with AVX-512 popcount scans 10x faster, while the probes, cache misses, cost the same),
    so a database measures its machine's (:func:`dmarl.features.novelty.machine_costs`)."""

    probe_ns: float = _NS_PROBE
    candidate_ns: float = _NS_CANDIDATE
    scan_row_ns: float = _NS_SCAN_ROW


XEON = Costs()
"""The costs measured on the project's Xeon, where the plans were first tuned."""


@dataclass(frozen=True)
class Plan:
    """``substrings`` tables of ``key_bits`` bits each, probed within ``radius`` bits."""

    threshold: int
    substrings: int
    key_bits: int
    radius: int

    def __post_init__(self) -> None:
        if self.substrings * (self.radius + 1) <= self.threshold:
            raise ValueError(f"{self} is not exact: substrings x (radius + 1) must exceed the threshold")
        if self.substrings * self.key_bits > BITS:
            raise ValueError(f"{self}: the substrings do not fit 256 bits")
        if not 6 <= self.key_bits <= _MAX_KEY_BITS:  # 64 buckets or more: whole words of occupancy bits
            raise ValueError(f"{self}: key_bits must be 6..{_MAX_KEY_BITS}")

    @property
    def probes(self) -> int:
        """Buckets probed per table and query."""
        return sum(comb(self.key_bits, i) for i in range(self.radius + 1))

    def expected_candidates(self, n: int) -> float:
        """Candidates per query among ``n`` stored rows of uniformly random bits."""
        return self.substrings * n * self.probes / (1 << self.key_bits)

    def cost_ns(self, n: int, costs: Costs = XEON) -> float:
        """Predicted time of one query that finds nothing (the worst case)."""
        return costs.probe_ns * self.substrings * self.probes + costs.candidate_ns * self.expected_candidates(
            n
        )


def plan(threshold: int, n: int, costs: Costs = XEON, margin: float = _MIN_GAIN) -> Plan | None:
    """The cheapest exact plan for ``n`` stored rows, or None when hashing is not predicted to
    beat a full scan by ``margin`` (``_MIN_GAIN`` unless told) on a machine with these
    ``costs`` (small databases; large thresholds, which need so many short substrings that
    their buckets hold much of the database; a machine whose scan is fast)."""
    best: Plan | None = None
    for radius in range(_MAX_RADIUS + 1):
        m = -(-(threshold + 1) // (radius + 1))  # the fewest substrings with m (r + 1) > T
        b = min(BITS // m, _MAX_KEY_BITS)
        if b < _MIN_KEY_BITS:
            continue
        p = Plan(threshold, m, b, radius)
        if best is None or p.cost_ns(n, costs) < best.cost_ns(n, costs):
            best = p
    if best is None or best.cost_ns(n, costs) * margin > costs.scan_row_ns * n:
        return None
    return best


def flip_masks(bits: int, radius: int) -> npt.NDArray[np.int64]:
    """Every ``bits``-bit mask with at most ``radius`` ones, by number of ones (0 first)."""
    masks = [0]
    for r in range(1, radius + 1):
        masks.extend(sum(1 << i for i in c) for c in combinations(range(bits), r))
    return np.array(masks, dtype=np.int64)


_AVAILABLE: list[bool] = []


def available() -> bool:
    """Whether numba imports (without it the database scans instead); asked once a process."""
    if not _AVAILABLE:
        try:
            importlib.import_module("numba")
            _AVAILABLE.append(True)
        except ImportError:  # numba is a declared dependency; tested with the import blocked
            _AVAILABLE.append(False)
    return _AVAILABLE[0]


_KERNELS: list[Any] = []


def _kernels() -> Any:
    """(build, query_keys, query): compiled on first use."""
    if not _KERNELS:
        _KERNELS.append(_compile())
    return _KERNELS[0]


def _compile() -> Any:
    kernels = importlib.import_module("dmarl.features._mih_kernels")
    return kernels.build, kernels.query_keys, kernels.query


def _words(desc: U8) -> tuple[npt.NDArray[np.uint64], npt.NDArray[np.uint64]]:
    """(native words for the distance, big-endian words for the keys), each (N, 4)."""
    d = np.ascontiguousarray(desc)
    return d.view(np.uint64), d.view(">u8").astype(np.uint64)


class MultiIndex:
    """The multi-index over ``desc`` (uint8 (N, 32)) for ``p.threshold``."""

    def __init__(self, desc: U8, p: Plan) -> None:
        n = desc.shape[0]
        self.plan = p
        self.size = n
        rows, be = _words(desc)
        self._table = np.empty((p.substrings * n, WORDS), np.uint64)
        dtype = np.int64 if p.substrings * n >= 2**31 else np.int32
        self._offsets = np.empty(p.substrings * ((1 << p.key_bits) + 1), dtype)
        self._occupied = np.empty(p.substrings * ((1 << p.key_bits) // 64), np.uint64)
        self._masks = flip_masks(p.key_bits, p.radius)
        build = _kernels()[0]
        build(rows, be, p.substrings, p.key_bits, self._table, self._offsets, self._occupied)

    @property
    def nbytes(self) -> int:
        return int(self._table.nbytes + self._offsets.nbytes + self._occupied.nbytes)

    def seen(self, q: U8, max_candidates: int | None = None) -> tuple[BoolArray, BoolArray]:
        """(seen, settled) per query (uint8 (N, 32)): ``seen`` when a stored descriptor is
        within the threshold; ``settled`` False where the query's buckets held more than
        ``max_candidates`` rows before a witness was found (its ``seen`` is then False and the
        caller must scan it; ``max_candidates`` >= 0). Releases the GIL: threads may query one
        index at once."""
        if max_candidates is not None and max_candidates < 0:
            raise ValueError(f"max_candidates must be >= 0, got {max_candidates}")
        nq = q.shape[0]
        seen = np.zeros(nq, dtype=bool)
        settled = np.ones(nq, dtype=bool)
        if nq == 0 or self.size == 0:
            return seen, settled
        p = self.plan
        limit = p.substrings * self.size if max_candidates is None else int(max_candidates)
        rows, be = _words(q)
        _, query_keys, query = _kernels()
        qkeys = query_keys(be, p.substrings, p.key_bits)
        query(
            rows,
            qkeys,
            p.substrings,
            p.key_bits,
            self._masks,
            self._offsets,
            self._occupied,
            self._table,
            p.threshold,
            limit,
            seen,
            settled,
        )
        return seen, settled
