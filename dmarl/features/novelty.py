"""The mission descriptor database and its exact Hamming novelty check (pure, no I/O).

A 256-bit descriptor is *new* when its Hamming distance to every descriptor already stored
exceeds the threshold (``reward.hamming_threshold``); an empty database calls everything
new. :meth:`DescriptorDatabase.check_and_add` judges a whole picture against the database as
it was before that picture, then inserts all of the picture's new descriptors (two new
descriptors of the same picture that are close to each other are both inserted).

Exactness: the answer is the brute-force answer, ``min_j d(q, x_j) > threshold``, computed
without approximation. Speed comes from five things that cannot change the answer:

1. a multi-index (:mod:`dmarl.features.mih`, compiled with numba): from 8192 stored
   descriptors on, where the threshold allows (40 bits: 14 tables of 18-bit substrings,
   probed within 2 bits) and where it is predicted to beat the scan with this machine's
   costs (:func:`scan_row_ns`, :func:`machine_costs`, measured once a process: an AMD
   EPYC's AVX-512 popcount scans 100k rows nearly as fast as the index probes them, only
   1.3x slower where nothing is found, a Xeon's several times slower; where the index is
   predicted cheaper, but less than 3x, the next batch of 64 open queries or more is
   answered both ways and the faster way kept until the next rebuild), a descriptor
   within the threshold must share a substring within
   the probe radius (the pigeonhole bound), so only the few rows in the probed buckets are
   compared, in full. Rows stored since the index was built (at most 1/8 of it) are scanned,
   and so is a query whose buckets hold more than a quarter of the database; the index is
   rebuilt over everything when that tail grows past 1/8;
2. a fast exact kernel for the scans: ``faiss.hammings`` (the full query x block distance
   matrix with a SIMD popcount, about 2x faster per pair than ``IndexBinaryFlat.search``) on
   blocks of 2048 stored descriptors, spread over worker threads (faiss releases the GIL);
3. early exit per query: a query is settled as "seen" at the first block (or bucket) that
   holds a stored descriptor within the threshold (a witness);
4. block order: blocks are scanned newest first, and a probe of 32 queries, settled first,
   counts which blocks hold their witnesses; the rest of the picture visits those blocks
   first (a picture's witnesses lie in the few earlier pictures that overlap it);
5. an exact-duplicate index (a hash set of the stored 32-byte strings) where the scan runs:
   a revisit that renders the very same picture finds those witnesses without any scan (the
   multi-index finds them in its first probe).

A query is only called "seen" with a concrete stored descriptor within the threshold, and
only called "new" after it was compared with every stored descriptor, so the answer does not
depend on the index, the block order, the probe, the thread schedule or the backend. Without
faiss a pure numpy kernel (``np.bitwise_count`` on uint64 words) gives the same answers
about 7-10x slower; without numba (or with ``multi_index=False``) everything is scanned
(docs/features.md has the measured speeds).

Imports: numpy, faiss (optional), dmarl.features.mih, dmarl.errors.
"""

from __future__ import annotations

import importlib
import os
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import numpy.typing as npt

from dmarl.errors import ConfigError
from dmarl.features import mih

if TYPE_CHECKING:
    from concurrent.futures import ThreadPoolExecutor

    from dmarl.features.views import ViewIndex

_faiss: Any = None
"""The faiss module once imported (lazily: importing it costs 0.2 s, and pictures of known
views never need it)."""

U8 = npt.NDArray[np.uint8]
BoolArray = npt.NDArray[np.bool_]
I32 = npt.NDArray[np.int32]
I64 = npt.NDArray[np.int64]

Backend = Literal["auto", "faiss", "numpy"]

DESCRIPTOR_BYTES = 32
DESCRIPTOR_BITS = 8 * DESCRIPTOR_BYTES

_FAISS_BLOCK = 2048
"""Stored descriptors per faiss block: the (queries x block) int32 distance matrix of a
500-descriptor picture is 4 MB, about one core's L2 cache; blocks this size also give early
exit a fine grain."""
_NUMPY_BLOCK = 1024
"""Stored descriptors per numpy block: the (queries x block) uint64 temporary is 4 MB."""
_PARALLEL_MIN_PAIRS = 2_000_000
"""Below this many query x stored pairs one thread is faster than handing work to a pool."""
_PROBE = 32
"""Queries settled first to learn which blocks hold a picture's witnesses."""
_PROBE_MIN_BLOCKS = 4
"""Below this many blocks the probe cannot save enough to pay for itself."""
_MIN_CAPACITY = 1024
_INDEX_MIN_ROWS = 8192
"""Below this many stored rows the scan is as fast as the multi-index (``mih.plan`` decides
above it)."""
_INDEX_MAX_ROWS = 1_000_000
"""The multi-index keeps its tables below about 450 MB at T = 40 (14 copies of the rows; up
to 550 MB at other thresholds, and twice that while a rebuild holds the old index and the
new); larger databases are scanned."""
_INDEX_TAIL_SHARE = 8
"""Rows stored after the index was built are scanned until they are this share of it
(1/8), then the index is rebuilt over everything: rebuilds cost O(rows) and come
geometrically further apart, so a mission pays a constant per stored row."""
_INDEX_TAIL_MIN = 4096
_RACE_MARGIN = 1.0
"""A plan predicted cheaper than the scan, but not by ``mih._MIN_GAIN``, is contested: the
prices behind it are measured on random rows in a few milliseconds, and on a shared machine
they move 2-4x between processes (docs/features.md), so the first batch of at least
``_RACE_MIN_QUERIES`` open queries decides by answering both ways."""
_RACE_MIN_QUERIES = 64
"""Open queries a batch needs to decide a race (fewer time the calls' overheads, not the
ways): a smaller batch is answered by the index and the race waits."""
_RACE_WARM_QUERIES = 8
"""Queries the index answers untimed before its leg of a race (its first call in a process
pays for dispatch and threads: 9 against 6 ms a batch at 20k rows, measured)."""
_INDEX_CANDIDATE_SHARE = 4
"""A query whose buckets hold more than 1/4 of the indexed rows is scanned instead."""
_INDEX_PARALLEL_MIN = 64
"""Queries at which the multi-index lookups are split between worker threads."""
_PAIRS_CELLS = 1 << 20
"""Distance-matrix cells per block of ``hamming_pairs`` (4 MB of int32: about an L2 cache)."""


def faiss_available() -> bool:
    """Whether the faiss kernel can be used (faiss imports and passes a self-check)."""
    return _faiss_ok()


_FAISS_CHECKED: list[bool] = []


def _faiss_ok() -> bool:
    global _faiss
    if not _FAISS_CHECKED:
        try:  # faiss-cpu is a declared dependency, but the numpy kernel keeps dmarl usable without it
            _faiss = importlib.import_module("faiss")
        except ImportError:  # pragma: no cover - exercised only where faiss is missing
            _faiss = None
        _FAISS_CHECKED.append(_faiss is not None and _faiss_self_check())
    return _FAISS_CHECKED[0]


def _faiss_self_check() -> bool:
    """Compare faiss.hammings with the numpy kernel on a fixed case (guards ABI drift)."""
    rng = np.random.default_rng(12345)
    a = rng.integers(0, 256, (7, DESCRIPTOR_BYTES), dtype=np.uint8)
    b = rng.integers(0, 256, (9, DESCRIPTOR_BYTES), dtype=np.uint8)
    try:
        got = _faiss_min_distances(a, b, np.empty(a.shape[0] * b.shape[0], np.int32))
    except Exception:  # pragma: no cover - a broken faiss install; fall back to numpy
        return False
    return bool(np.array_equal(got, _numpy_min_distances(a, b)))


def _faiss_distances(q: U8, block: U8, scratch: I32) -> I32:
    """The (queries x block) Hamming distance matrix (a view into ``scratch``)."""
    nq, nb = q.shape[0], block.shape[0]
    dis = scratch[: nq * nb].reshape(nq, nb)
    sp = _faiss.swig_ptr
    _faiss.hammings(sp(q), sp(block), nq, nb, DESCRIPTOR_BYTES, sp(dis))
    return dis


def _faiss_min_distances(q: U8, block: U8, scratch: I32) -> I32:
    out: I32 = _faiss_distances(q, block, scratch).min(axis=1)
    return out


def _numpy_distances(q: U8, block: U8) -> npt.NDArray[np.uint16]:
    """The (queries x block) Hamming distance matrix, numpy only."""
    nq, nb = q.shape[0], block.shape[0]
    if not hasattr(np, "bitwise_count"):  # pragma: no cover - numpy < 2.0: a byte lookup table
        lut: npt.NDArray[np.uint16] = _POPCOUNT8[q[:, None, :] ^ block[None, :, :]].sum(
            axis=2, dtype=np.uint16
        )
        return lut
    # word by word into preallocated (queries x block) arrays: a reduction over a trailing
    # axis of 4 words is several times slower in numpy than four elementwise passes
    q64, b64 = q.view(np.uint64), block.view(np.uint64)
    xor = np.empty((nq, nb), np.uint64)
    bits = np.empty((nq, nb), np.uint8)
    acc = np.zeros((nq, nb), np.uint16)  # up to 256: does not fit uint8
    for w in range(DESCRIPTOR_BYTES // 8):
        np.bitwise_xor(q64[:, w : w + 1], b64[None, :, w], out=xor)
        np.bitwise_count(xor, out=bits)
        np.add(acc, bits, out=acc)
    return acc


def _numpy_min_distances(q: U8, block: U8) -> I32:
    out: I32 = _numpy_distances(q, block).min(axis=1).astype(np.int32)
    return out


def hamming_pairs(q: U8, db: U8, threshold: int, backend: Backend = "auto") -> tuple[I32, I32]:
    """Every pair ``(i, j)`` with ``d(q[i], db[j]) <= threshold``: (query rows, db rows),
    int32, ordered by j block then row-major; exact (the full distance matrix, blockwise)."""
    q, db = _check(q), _check(db)
    rows: list[I32] = []
    cols: list[I32] = []
    use_faiss = backend != "numpy" and _faiss_ok()
    nq = q.shape[0]
    if nq == 0 or db.shape[0] == 0:
        return np.zeros(0, np.int32), np.zeros(0, np.int32)
    step = max(1, _PAIRS_CELLS // nq)
    scratch = np.empty(nq * min(step, db.shape[0]), dtype=np.int32) if use_faiss else None
    for lo in range(0, db.shape[0], step):
        block = db[lo : lo + step]
        dis = _faiss_distances(q, block, scratch) if scratch is not None else _numpy_distances(q, block)
        flat = np.flatnonzero(dis.ravel() <= threshold)
        r, c = np.divmod(flat, block.shape[0])
        rows.append(r.astype(np.int32))
        cols.append((c + lo).astype(np.int32))
    return np.concatenate(rows), np.concatenate(cols)


_POPCOUNT8 = np.array([bin(i).count("1") for i in range(256)], dtype=np.uint8)

_POOLS: dict[int, ThreadPoolExecutor] = {}
_POOLS_LOCK = threading.Lock()
if hasattr(os, "register_at_fork"):  # a forked child has none of the parent's threads: start afresh
    os.register_at_fork(after_in_child=_POOLS.clear)


def _pool(workers: int) -> ThreadPoolExecutor:
    """A process-wide pool of worker threads (a cache of threads, no state that affects results)."""
    from concurrent.futures import ThreadPoolExecutor  # here: a process without a pool never loads it

    with _POOLS_LOCK:
        if workers not in _POOLS:
            _POOLS[workers] = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="dmarl-novelty")
        return _POOLS[workers]


def _default_threads() -> int:
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, min(8, usable))


class DescriptorDatabase:
    """The mission-wide set of 256-bit descriptors with an exact novelty test.

    ``threshold``: a descriptor is new when its Hamming distance to every stored descriptor is
    strictly greater than this (bits, 0..255). ``backend``: ``"faiss"``, ``"numpy"`` or
    ``"auto"`` (faiss when available); every backend gives the same answers. ``threads``:
    worker threads for large scans (default: the CPUs this process may use, at most 8).
    ``multi_index``: use the multi-index for large databases (False: always scan; the same
    answers). ``views``: a :class:`~dmarl.features.views.ViewIndex` of known views (same threshold);
    a picture checked with ``view=`` its id there is judged by the index's match tables
    instead of a scan (same answer, see the module doc of :mod:`dmarl.features.views`).

    One owner at a time: the methods are not safe to call concurrently on one database (the
    mission controller holds it; use :meth:`copy` to hand a snapshot elsewhere).
    """

    def __init__(
        self,
        threshold: int,
        *,
        backend: Backend = "auto",
        threads: int | None = None,
        views: ViewIndex | None = None,
        multi_index: bool = True,
    ) -> None:
        if isinstance(threshold, bool) or not isinstance(threshold, int | np.integer):
            raise ConfigError(f"bad value for reward.hamming_threshold: {threshold!r}; expected an integer")
        if not 0 <= int(threshold) < DESCRIPTOR_BITS:
            raise ConfigError(f"bad value for reward.hamming_threshold: {threshold}; expected 0..255 bits")
        if backend not in ("auto", "faiss", "numpy"):
            raise ConfigError(f"unknown novelty backend {backend!r}: expected auto, faiss or numpy")
        if backend == "faiss" and not _faiss_ok():
            raise ConfigError(
                "novelty backend 'faiss' requested, but faiss is not importable: pip install faiss-cpu"
            )
        if threads is not None and threads < 1:
            raise ConfigError(f"novelty threads must be >= 1, got {threads}")
        if views is not None and views.threshold != int(threshold):
            raise ConfigError(
                f"the view index was built for threshold {views.threshold}, the database has {threshold}"
            )
        self._threshold = int(threshold)
        self._want: Backend = backend
        self._multi = bool(multi_index)
        self._indexes: dict[str, mih.MultiIndex] = {}
        """Slot ("stored", "foreign") -> the multi-index over a prefix of that buffer (immutable,
        so copies share it)."""
        self._racing: set[str] = set()
        """Slots whose index was built on a contested plan: their next query batch is answered
        by the index and by the scan, and the faster one is kept."""
        self._scan_won: dict[str, int] = {}
        """Slot -> the size of the index that lost its race to the scan (the rows it held): no
        index is built again until as many rows came since as would have rebuilt that one."""
        self._threads = int(threads) if threads is not None else _default_threads()
        self._buf: U8 = np.zeros((_MIN_CAPACITY, DESCRIPTOR_BYTES), dtype=np.uint8)
        self._n = 0
        """Stored descriptors, counting the ``_later`` ones not yet copied into ``_buf``."""
        self._buf_n = 0
        self._later: list[tuple[int, BoolArray]] = []
        """(view, mask) of known-view insertions not yet copied into ``_buf`` (the view
        index's descriptors never change): copied when something reads ``_buf``."""
        self._exact: set[bytes] = set()
        self._exact_n = 0
        """``_exact`` holds the first ``_exact_n`` stored rows (brought up to date by a scan)."""
        # known views: which of each view's descriptors are stored, and what came without a view
        self._views = views
        self._present: list[int] = []
        self._present_set: set[int] = set()
        self._ensured: dict[int, int] = {}
        """View -> how many of ``_present`` (append-only) its blocks were ensured with; blocks
        are never removed, so only the views present since then need checking."""
        self._inserted: BoolArray = np.zeros(0, dtype=bool)
        self._foreign: U8 = np.zeros((0, DESCRIPTOR_BYTES), dtype=np.uint8)
        self._foreign_n = 0

    # ------------------------------------------------------------------ properties

    @property
    def threshold(self) -> int:
        """Hamming threshold in bits: new means distance > threshold to every stored one."""
        return self._threshold

    @property
    def backend(self) -> Literal["faiss", "numpy"]:
        """The kernel of scans (faiss is imported on first need)."""
        return "faiss" if self._want != "numpy" and _faiss_ok() else "numpy"

    @property
    def views(self) -> ViewIndex | None:
        """The index of known views, if any."""
        return self._views

    def __len__(self) -> int:
        return self._n

    def __repr__(self) -> str:
        return f"DescriptorDatabase(threshold={self._threshold}, n={self._n}, backend={self._want!r})"

    def descriptors(self) -> U8:
        """The stored descriptors, uint8 (M, 32), in insertion order (a read-only view)."""
        self._settle()
        view = self._buf[: self._n]
        view.flags.writeable = False
        return view

    def copy(self) -> DescriptorDatabase:
        """An independent database with the same contents and settings (the view index,
        which only ever grows, is shared)."""
        other = DescriptorDatabase(
            self._threshold,
            backend=self._want,
            threads=self._threads,
            views=self._views,
            multi_index=self._multi,
        )
        other._indexes = dict(self._indexes)
        other._racing = set(self._racing)
        other._scan_won = dict(self._scan_won)
        self._settle()
        other._buf = self._buf.copy()
        other._n = other._buf_n = self._n
        other._exact = set(self._exact)
        other._exact_n = self._exact_n
        other._present = list(self._present)
        other._present_set = set(self._present_set)
        other._ensured = dict(self._ensured)
        other._inserted = self._inserted.copy()
        other._foreign = self._foreign.copy()
        other._foreign_n = self._foreign_n
        return other

    # ------------------------------------------------------------------ operations

    def add(self, desc: U8) -> None:
        """Insert descriptors (uint8 (N, 32)) unconditionally (as descriptors of no known view)."""
        d = _check(desc)
        self._append(d)
        if self._views is not None and d.shape[0]:
            self._foreign = _grow(self._foreign, self._foreign_n, d)
            self._foreign_n += d.shape[0]

    def _append(self, d: U8) -> None:
        self._settle()
        self._write(d)
        self._n = self._buf_n

    def _write(self, d: U8) -> None:
        """Copy ``d`` into ``_buf`` after its filled rows (``_n`` already counts what is owed)."""
        n_new = self._buf_n + d.shape[0]
        if n_new > self._buf.shape[0]:
            self._buf = _grow(self._buf, self._buf_n, np.zeros((0, DESCRIPTOR_BYTES), np.uint8), n_new)
        self._buf[self._buf_n : n_new] = d
        self._buf_n = n_new

    def _settle(self) -> None:
        """Copy the known-view insertions still owed into ``_buf``."""
        if self._later:
            assert self._views is not None
            later, self._later = self._later, []
            for view, mask in later:
                self._write(self._views.descriptors(view)[mask])

    def is_new(self, desc: U8, view: int | None = None) -> BoolArray:
        """Per descriptor (uint8 (N, 32)): True when every stored one is more than ``threshold``
        away. ``view``: the picture's id in the database's view index (a faster lookup)."""
        q = _check(desc)
        return self._is_new(q, self._known(q, view))

    def _is_new(self, q: U8, view: int | None) -> BoolArray:
        if view is not None:
            return self._new_known(q, view)
        new = np.ones(q.shape[0], dtype=bool)
        if q.shape[0] == 0 or self._n == 0:
            return new
        self._settle()
        if self._index("stored", self._buf, self._n) is not None:
            # the multi-index's first probe holds an exact duplicate (a witness at distance
            # 0), and the scan of its tail finds one there: a set of the stored rows would
            # only add its lookups (1.14-1.19x slower checks at 10k rows, 1.03-1.07x at 100k)
            seen = np.zeros(q.shape[0], dtype=bool)
        else:
            if self._exact_n < self._n:
                self._exact.update(row.tobytes() for row in self._buf[self._exact_n : self._n])
                self._exact_n = self._n
            # exact duplicates are witnesses at distance 0, found without a scan
            seen = np.fromiter((row.tobytes() in self._exact for row in q), dtype=bool, count=q.shape[0])
        self._scan(q, seen, self._buf, self._n, "stored")
        new &= ~seen
        return new

    def check_and_add(self, desc: U8, view: int | None = None) -> BoolArray:
        """Novelty of a picture's descriptors, then insert the new ones; returns the mask.

        Novelty is judged against the database as it was before this call: descriptors of the
        same picture are not compared with each other, and every new one is inserted.
        ``view``: the picture's id in the view index, or None (a picture of no known view).
        """
        q = _check(desc)
        view = self._known(q, view)
        new = self._is_new(q, view)
        if view is None:
            self.add(q[new])
            return new
        assert self._views is not None
        n_new = int(np.count_nonzero(new))
        if n_new:  # copied into the buffer when it is read (a mission's lookups never read it)
            self._later.append((view, new.copy()))
            self._n += n_new
        if view not in self._present_set:
            self._present_set.add(view)
            self._present.append(view)
        off = self._views.offset(view)
        self._inserted[off : off + new.shape[0]] |= new
        return new

    # ------------------------------------------------------------------ known views

    def _known(self, q: U8, view: int | None) -> int | None:
        """``view`` when the index knows it with exactly these descriptors, else None."""
        if view is None or self._views is None or not self._views.holds(view, q):
            return None
        return view

    def _new_known(self, q: U8, view: int) -> BoolArray:
        """Which of the picture's descriptors have no stored one within the threshold: the
        stored descriptors of known views through the match tables, the rest by a scan."""
        views = self._views
        assert views is not None
        done = self._ensured.get(view, 0)
        if done < len(self._present):  # only views present since the last time are new partners
            views.ensure(view, self._present[done:])
            self._ensured[view] = len(self._present)
        if self._inserted.shape[0] < views.total:
            grown = np.zeros(views.total, dtype=bool)
            grown[: self._inserted.shape[0]] = self._inserted
            self._inserted = grown
        rows, cols = views.relation(view)
        new = np.ones(q.shape[0], dtype=bool)
        if rows.size:
            new[rows.compress(self._inserted.take(cols))] = False  # (take/compress: faster than [])
        if self._foreign_n:
            seen = ~new
            self._scan(q, seen, self._foreign, self._foreign_n, "foreign")
            new = ~seen
        return new

    # ------------------------------------------------------------------ the scan

    def _scan(self, q: U8, seen: BoolArray, buf: U8, n: int, slot: str) -> None:
        """Set ``seen[i]`` for every query with a descriptor of ``buf[:n]`` within the threshold:
        the multi-index over the rows it holds, the scan over the rest (and for the queries
        the index left unsettled)."""
        index = self._index(slot, buf, n)
        if index is None:
            self._scan_rows(q, seen, ~seen, buf, 0, n)
            return
        if slot in self._racing and int(np.count_nonzero(~seen)) >= _RACE_MIN_QUERIES:
            # a contested plan: this batch is answered both ways (the same answer, both exact)
            # and the faster way is kept until the next rebuild point
            self._racing.discard(slot)
            other = seen.copy()
            open_ = np.flatnonzero(~seen)
            index.seen(np.ascontiguousarray(q[open_[:_RACE_WARM_QUERIES]]))  # first-call costs, untimed
            t0 = _clock()
            self._scan_indexed(index, q, seen, buf, n)
            t1 = _clock()
            self._scan_rows(q, other, ~other, buf, 0, n)
            t2 = _clock()
            if t2 - t1 < t1 - t0:
                del self._indexes[slot]
                self._scan_won[slot] = index.size
            else:
                self._scan_won.pop(slot, None)
            return
        self._scan_indexed(index, q, seen, buf, n)

    def _scan_indexed(self, index: mih.MultiIndex, q: U8, seen: BoolArray, buf: U8, n: int) -> None:
        """``_scan`` through the multi-index: its rows looked up, the tail and the queries it
        left unsettled scanned."""
        todo = np.flatnonzero(~seen)
        if todo.size == 0:
            return
        hit, settled = self._lookup(index, np.ascontiguousarray(q[todo]))
        seen[todo[hit]] = True
        heavy = np.zeros_like(seen)
        heavy[todo[~settled]] = True
        if heavy.any():  # crowded buckets: these queries are scanned over every row
            self._scan_rows(q, seen, heavy, buf, 0, n)
        if n > index.size:  # rows stored since the index was built
            self._scan_rows(q, seen, ~seen & ~heavy, buf, index.size, n)

    def warm_up(self) -> threading.Thread | None:
        """Measure this machine's prices (:func:`scan_row_ns`, :func:`machine_costs`) and load
        the multi-index's compiled kernels now, on a daemon thread, as :meth:`_index` would
        the first time the database passes 8192 rows: about 1 s once a process (numba's
        import and first call, the calibration), which a flight would otherwise spend at
        that picture while its drones hover. A mission of real drones starts it before
        take-off. Only speed depends on it; the same locks keep the real call from measuring
        twice, and a failure is left to the real call (None: nothing to do)."""
        if not self._multi:
            return None

        def run() -> None:
            try:
                backend = self.backend
                scan = scan_row_ns(backend)
                hopeful = mih.Costs(mih.XEON.probe_ns * _HOPEFUL, mih.XEON.candidate_ns * _HOPEFUL, scan)
                if mih.available() and mih.plan(self._threshold, _INDEX_MAX_ROWS, hopeful) is not None:
                    machine_costs(backend, self._threshold)
            except Exception:  # a warm-up only: the real call raises what is wrong
                pass

        thread = threading.Thread(target=run, name="dmarl-novelty-warm-up", daemon=True)
        thread.start()
        return thread

    def _index(self, slot: str, buf: U8, n: int) -> mih.MultiIndex | None:
        """The multi-index of ``slot``, rebuilt when the rows stored since are too many; None
        where the scan is as fast (few rows, a large threshold, no numba, or turned off) or
        won the last race, and then no index is kept. An index built on a contested plan is
        raced by :meth:`_scan`."""
        index = self._indexes.get(slot)
        if index is not None and n - index.size <= _tail_rows(index.size) and n <= _INDEX_MAX_ROWS:
            return index
        index = self._new_index(slot, buf, n)
        if index is None:  # a stale index is not kept (up to 450 MB)
            self._indexes.pop(slot, None)
            self._racing.discard(slot)
        return index

    def _new_index(self, slot: str, buf: U8, n: int) -> mih.MultiIndex | None:
        """A new multi-index over ``buf[:n]`` where one is worth building (see ``_index``)."""
        if not self._multi or n < _INDEX_MIN_ROWS or n > _INDEX_MAX_ROWS:
            return None
        won = self._scan_won.get(slot)
        if won is not None and n - won <= _tail_rows(won):
            return None  # the scan won the last race, at nearly this size
        if not mih.available():
            return None
        scan = scan_row_ns(self.backend)
        hopeful = mih.Costs(mih.XEON.probe_ns * _HOPEFUL, mih.XEON.candidate_ns * _HOPEFUL, scan)
        if mih.plan(self._threshold, n, hopeful) is None:  # no index could beat this scan
            return None
        costs = machine_costs(self.backend, self._threshold)
        p = mih.plan(self._threshold, n, costs)
        contested = p is None
        if p is None:
            p = mih.plan(self._threshold, n, costs, margin=_RACE_MARGIN)
        if p is None:
            return None
        index = self._indexes[slot] = mih.MultiIndex(buf[:n], p)
        if contested:
            self._racing.add(slot)
        else:
            self._racing.discard(slot)
            self._scan_won.pop(slot, None)
        return index

    def _lookup(self, index: mih.MultiIndex, q: U8) -> tuple[BoolArray, BoolArray]:
        """``index.seen`` on worker threads (its kernel releases the GIL)."""
        limit = max(1, index.size // _INDEX_CANDIDATE_SHARE)
        workers = min(self._threads, q.shape[0] // _INDEX_PARALLEL_MIN)
        if workers <= 1:
            return index.seen(q, limit)
        # interleaved rows: a picture's new descriptors (the slow queries) are spread evenly
        parts = [q[w::workers] for w in range(workers)]
        futures = [_pool(workers).submit(index.seen, part, limit) for part in parts]
        hit = np.empty(q.shape[0], dtype=bool)
        settled = np.empty(q.shape[0], dtype=bool)
        for w, f in enumerate(futures):
            hit[w::workers], settled[w::workers] = f.result()
        return hit, settled

    def _scan_rows(self, q: U8, seen: BoolArray, todo: BoolArray, buf: U8, lo: int, n: int) -> None:
        """Set ``seen[i]`` for the queries in ``todo`` with a descriptor of ``buf[lo:n]`` within
        the threshold (blocks, early exit, probe)."""
        step = _FAISS_BLOCK if self.backend == "faiss" else _NUMPY_BLOCK
        # blocks of the stored array, newest first: the pictures just before this one overlap it most
        blocks = [(max(lo, hi - step), hi) for hi in range(n, lo, -step)]
        todo = todo & ~seen
        n_todo = int(todo.sum())
        if n_todo == 0:
            return
        if n_todo >= 2 * _PROBE and len(blocks) >= _PROBE_MIN_BLOCKS:
            # Probe: settle a spread sample of the queries first and count in which blocks
            # their witnesses lie; the witnesses of one picture cluster in the few earlier
            # pictures that overlap it, so the rest of the queries visit those blocks first.
            # The probe queries are settled for good (seen, or compared with every block).
            idx = np.flatnonzero(todo)
            probe = np.zeros_like(todo)
            probe[idx[np.linspace(0, idx.size - 1, _PROBE).astype(np.int64)]] = True
            hits = np.zeros(len(blocks), dtype=np.int64)
            self._run(q, seen, probe, buf, n - lo, blocks, hits)
            order = np.argsort(-hits, kind="stable")  # most witnesses first, ties newest first
            blocks = [blocks[i] for i in order]
            todo &= ~probe
        self._run(q, seen, todo, buf, n - lo, blocks, None)

    def _run(
        self,
        q: U8,
        seen: BoolArray,
        todo: BoolArray,
        buf: U8,
        n: int,
        blocks: list[tuple[int, int]],
        hits: I64 | None,
    ) -> None:
        """Scan ``blocks`` (``n`` rows in all) for the queries in ``todo`` (early exit per query),
        on worker threads."""
        workers = self._threads
        if int(todo.sum()) * n < _PARALLEL_MIN_PAIRS:
            workers = 1
        workers = max(1, min(workers, len(blocks)))
        # Each worker takes every workers-th block (so all of them walk the block order
        # together) and shares the `seen` mask: a worker only ever sets True, for a query with
        # a witness in its block, so the race is benign and the result schedule-independent.
        numbered = list(enumerate(blocks))
        parts = [numbered[w::workers] for w in range(workers)]
        if workers == 1:
            self._scan_blocks(q, seen, todo, buf, parts[0], hits)
            return
        futures = [_pool(workers).submit(self._scan_blocks, q, seen, todo, buf, part, hits) for part in parts]
        for f in futures:
            f.result()

    def _scan_blocks(
        self,
        q: U8,
        seen: BoolArray,
        todo: BoolArray,
        buf: U8,
        blocks: list[tuple[int, tuple[int, int]]],
        hits: I64 | None,
    ) -> None:
        kernel: Callable[[U8, U8], I32]
        if self.backend == "faiss":
            step = max(hi - lo for _, (lo, hi) in blocks)
            scratch = np.empty(int(todo.sum()) * step, dtype=np.int32)

            def kernel(a: U8, b: U8) -> I32:
                return _faiss_min_distances(a, b, scratch)
        else:
            kernel = _numpy_min_distances
        th = self._threshold
        for i, (lo, hi) in blocks:
            live = np.flatnonzero(todo & ~seen)
            if live.size == 0:
                return
            found = live[kernel(np.ascontiguousarray(q[live]), buf[lo:hi]) <= th]
            seen[found] = True
            if hits is not None:
                hits[i] += found.size


_clock: Callable[[], float] = time.perf_counter
"""The clock races are timed with (replaced in tests)."""

_COSTS: dict[tuple[str, int], mih.Costs] = {}
_SCAN_NS: dict[str, float] = {}
_COSTS_LOCK = threading.RLock()
_CALIBRATION_ROWS = 65536
_CALIBRATION_QUERIES = 64
_HOPEFUL = 0.1
"""The index's own price is measured only where even probes and candidates this much
cheaper than the Xeon's could beat the machine's scan (measuring loads numba's kernels:
about 0.4 s the first time in a process; prices measured so far: 0.25-1.5x the Xeon's)."""


def scan_row_ns(backend: str) -> float:
    """This machine's price of a scan: ns per stored row and query with ``backend``'s kernel,
    on random descriptors (no witness, no early exit), best of 5; measured once a process
    (15-60 ms on the AMD EPYC, faiss's first call included)."""
    with _COSTS_LOCK:
        if backend not in _SCAN_NS:
            _SCAN_NS[backend] = _measure_scan(backend)
        return _SCAN_NS[backend]


def machine_costs(backend: str, threshold: int) -> mih.Costs:
    """This machine's costs of a scan and of the multi-index, measured once a process on
    random descriptors, which find no witness (the worst case the plans are priced for): the
    scan's (:func:`scan_row_ns`), and the multi-index's probe and candidate costs scaled by how
    its queries ran against the Xeon's prices (:data:`dmarl.features.mih.XEON`), best of 5
    on 65,536 rows and 64 queries (70-190 ms on the AMD EPYC once numba has loaded). Without
    numba, or at a threshold no plan hashes, the index keeps the Xeon's prices. Only speed
    depends on it: every plan and the scan give the same answers."""
    key = (backend, threshold)
    with _COSTS_LOCK:
        if key not in _COSTS:
            _COSTS[key] = _measure_index(threshold, scan_row_ns(backend))
        return _COSTS[key]


def _best_of_5_ns(run: Callable[[], object]) -> float:
    run()  # first-call costs (page faults, thread start) are not the kernel's
    spent = []
    for _ in range(5):
        t0 = time.perf_counter()
        run()
        spent.append(time.perf_counter() - t0)
    return min(spent) * 1e9


def _calibration_rows() -> tuple[U8, U8]:
    rng = np.random.default_rng(0)
    rows = rng.integers(0, 256, (_CALIBRATION_ROWS, DESCRIPTOR_BYTES), dtype=np.uint8)
    q = rng.integers(0, 256, (_CALIBRATION_QUERIES, DESCRIPTOR_BYTES), dtype=np.uint8)
    return rows, q


def _measure_scan(backend: str) -> float:
    rows, q = _calibration_rows()
    if backend == "faiss" and _faiss_ok():
        step = _FAISS_BLOCK
        scratch = np.empty(q.shape[0] * step, dtype=np.int32)

        def scan() -> None:
            for lo in range(0, rows.shape[0], step):
                _faiss_min_distances(q, rows[lo : lo + step], scratch)
    else:

        def scan() -> None:
            for lo in range(0, rows.shape[0], _NUMPY_BLOCK):
                _numpy_min_distances(q, rows[lo : lo + _NUMPY_BLOCK])

    return float(_best_of_5_ns(scan) / (q.shape[0] * rows.shape[0]))


def _measure_index(threshold: int, scan_ns: float) -> mih.Costs:
    p = mih.plan(threshold, _INDEX_MAX_ROWS)  # the shape of plan a database would use
    if p is None or not mih.available():
        return mih.Costs(scan_row_ns=scan_ns)
    rows, q = _calibration_rows()
    index = mih.MultiIndex(rows, p)
    scale = float(_best_of_5_ns(lambda: index.seen(q)) / (q.shape[0] * p.cost_ns(rows.shape[0])))
    return mih.Costs(mih.XEON.probe_ns * scale, mih.XEON.candidate_ns * scale, scan_ns)


def _tail_rows(size: int) -> int:
    """Rows stored after an index of ``size`` rows (or a race at that size) that trigger a
    rebuild (or a new race)."""
    return max(_INDEX_TAIL_MIN, size // _INDEX_TAIL_SHARE)


def _grow(buf: U8, n: int, rows: U8, need: int = 0) -> U8:
    """``buf`` with ``rows`` written after its first ``n`` rows (capacity doubles)."""
    need = max(need, n + rows.shape[0])
    if need > buf.shape[0]:
        grown = np.zeros((max(need, 2 * buf.shape[0], _MIN_CAPACITY), DESCRIPTOR_BYTES), dtype=np.uint8)
        grown[:n] = buf[:n]
        buf = grown
    buf[n : n + rows.shape[0]] = rows
    return buf


def _check(desc: Any) -> U8:
    a = np.asarray(desc)
    if a.dtype != np.uint8 or a.ndim != 2 or a.shape[1] != DESCRIPTOR_BYTES:
        raise ValueError(f"expected uint8 descriptors of shape (N, 32), got {a.dtype} {a.shape}")
    return np.ascontiguousarray(a)
