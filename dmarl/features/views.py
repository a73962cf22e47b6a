"""Match tables between known views: the novelty check of a simulated picture as a lookup.

Role: in a simulated mission every picture is one of a few hundred *known views* (face,
cell, jitter variant), each always with the same descriptors. Whether a descriptor of view
``B`` has a stored descriptor within the threshold depends only on which descriptors of the
earlier views were stored. :class:`ViewIndex` keeps, for every pair of views ``(B, A)``
met in the same database, the *block* of index pairs ``(j, i)`` with
``d(B_j, A_i) <= threshold``, computed once with the exact kernel
(:func:`dmarl.features.novelty.hamming_pairs`). A database that knows which descriptors of
each view it stored (``DescriptorDatabase(..., views=index)``) then answers a picture of
``B`` with one gather over B's blocks:

    seen[j] = any(stored[A_i] for (j, i) in the blocks of B)

which is, descriptor for descriptor, the brute-force ``min_i d(B_j, x_i) <= threshold`` over
the stored descriptors ``x``: every stored descriptor of a known view is some ``A_i``, and
the blocks list every pair within the threshold. Descriptors stored without a view (real
drones, recordings) are still scanned. A block is a function of the two views' descriptors
and the threshold only, so blocks are kept across episodes and missions, and a
:class:`BlockStore` (the view store) can keep them across processes: an entry of view ``B``
names each partner by its key, and a loaded block is used only for a partner registered
under that key, after its indices are checked against both views' sizes.

A view is registered with its key (the view store's digest of everything the descriptors
depend on) and descriptors; registering a key again with other descriptors is refused
(``register`` answers None and the picture takes the general path). Pure: no I/O beyond the
``BlockStore`` handed in. Imports: numpy, dmarl.features.novelty.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Protocol

import numpy as np
import numpy.typing as npt

from dmarl.features.novelty import Backend, _check, hamming_pairs

U8 = npt.NDArray[np.uint8]
I32 = npt.NDArray[np.int32]
Block = tuple[I32, I32]
"""(rows in the view, rows in the partner) of every descriptor pair within the threshold."""


def _frozen(a: npt.NDArray[np.uint8]) -> bool:
    """Whether ``a``'s bytes cannot change: it and every array it views are read-only and
    the memory is a ``bytes`` object (as the view store's and the view cache's shots are)."""
    x: object = a
    while isinstance(x, np.ndarray):
        if x.flags.writeable:
            return False
        x = x.base
    return isinstance(x, bytes)


class BlockStore(Protocol):
    """Where blocks outlive a process (the view store implements it)."""

    def load_blocks(self, key: str, threshold: int) -> Mapping[str, Block]:
        """Blocks of the view stored under ``key``: partner key -> block."""
        ...

    def save_blocks(self, key: str, threshold: int, blocks: Mapping[str, Block]) -> None:
        """Keep the blocks of the view ``key`` (replacing what was kept)."""


class ViewIndex:
    """Known views' descriptors and the match blocks between them (see the module doc)."""

    def __init__(self, threshold: int, store: BlockStore | None = None, backend: Backend = "auto") -> None:
        self.threshold = int(threshold)
        self.store = store
        self.backend: Backend = backend
        self._keys: list[str] = []
        self._ids: dict[str, int] = {}
        self._desc: list[U8] = []
        self._offset: list[int] = []
        self.total = 0
        """Descriptors of all registered views (ids of stored descriptors run 0 .. total-1)."""
        self._blocks: list[dict[int, Block]] = []
        self._relation: list[Block | None] = []
        self._waiting: dict[str, list[tuple[int, Block]]] = {}
        """Loaded blocks whose partner is not registered yet: partner key -> (view, block)."""
        self._dirty: set[int] = set()
        self.computed = 0
        """Pairs of views whose block was computed (not loaded) by this index."""

    def __len__(self) -> int:
        return len(self._keys)

    # ------------------------------------------------------------------ views

    def register(self, key: str, descriptors: U8) -> int | None:
        """The id of view ``key`` (registered on first sight, its stored blocks loaded);
        None when ``key`` is known with other descriptors."""
        vid = self._ids.get(key)
        if vid is not None:
            return vid if self.holds(vid, descriptors) else None
        d = _check(descriptors)
        if not _frozen(d):  # kept as given when nothing can change it (a shot's descriptors)
            d = np.array(d, copy=True)
            d.setflags(write=False)
        vid = len(self._keys)
        self._keys.append(key)
        self._ids[key] = vid
        self._desc.append(d)
        self._offset.append(self.total)
        self.total += d.shape[0]
        self._blocks.append({})
        self._relation.append(None)
        for other, block in self._waiting.pop(key, []):
            self._install(other, vid, block)
        if self.store is not None:
            for partner, block in self.store.load_blocks(key, self.threshold).items():
                pid = self._ids.get(partner)
                if pid is None:
                    self._waiting.setdefault(partner, []).append((vid, block))
                elif pid not in self._blocks[vid]:
                    self._install(vid, pid, block)
        return vid

    def holds(self, vid: int, descriptors: U8) -> bool:
        """Whether view ``vid`` is registered with exactly these descriptors."""
        if not 0 <= vid < len(self._desc):
            return False
        mine = self._desc[vid]
        if mine is descriptors:  # the very array registered (frozen: see ``register``)
            return True
        return bool(mine.shape == np.shape(descriptors) and np.array_equal(mine, descriptors))

    def descriptors(self, vid: int) -> U8:
        """The descriptors view ``vid`` was registered with (read-only, never changed)."""
        return self._desc[vid]

    def key(self, vid: int) -> str:
        return self._keys[vid]

    def offset(self, vid: int) -> int:
        """Id of the view's first descriptor among all registered descriptors."""
        return self._offset[vid]

    def size(self, vid: int) -> int:
        return int(self._desc[vid].shape[0])

    # ------------------------------------------------------------------ blocks

    def _install(self, vid: int, pid: int, block: Block) -> bool:
        """Put a loaded block of (vid, pid) and its transpose in place, if its indices fit."""
        rows, cols = (np.asarray(a, dtype=np.int32) for a in block)
        if rows.shape != cols.shape or rows.ndim != 1:
            return False
        if rows.size and (
            rows.min() < 0 or cols.min() < 0 or rows.max() >= self.size(vid) or cols.max() >= self.size(pid)
        ):
            return False
        self._set(vid, pid, rows, cols)
        return True

    def _set(self, vid: int, pid: int, rows: I32, cols: I32) -> None:
        self._blocks[vid][pid] = (rows, cols)
        self._blocks[pid][vid] = (cols, rows)
        self._relation[vid] = None
        self._relation[pid] = None

    def ensure(self, vid: int, partners: Iterable[int]) -> None:
        """Compute the blocks of ``vid`` with every partner that has none yet (one exact
        kernel pass over the partners' descriptors together)."""
        have = self._blocks[vid]
        missing = [p for p in dict.fromkeys(partners) if p not in have]
        if not missing:
            return
        sizes = [self.size(p) for p in missing]
        db = np.concatenate([self._desc[p] for p in missing]) if missing else np.zeros((0, 32), np.uint8)
        rows, cols = hamming_pairs(self._desc[vid], db, self.threshold, self.backend)
        starts = np.cumsum([0, *sizes])
        owner = np.searchsorted(starts, cols, side="right") - 1
        for k, p in enumerate(missing):
            m = owner == k
            self._set(vid, p, rows[m], (cols[m] - starts[k]).astype(np.int32))
            self._dirty.update((vid, p))
        self.computed += len(missing)

    def relation(self, vid: int) -> Block:
        """All pairs of ``vid`` with every partner that has a block: (rows in vid, global
        ids of the partners' descriptors)."""
        rel = self._relation[vid]
        if rel is None:
            parts = list(self._blocks[vid].items())
            if parts:
                rows = np.concatenate([r for _, (r, _) in parts])
                cols = np.concatenate([c + self._offset[p] for p, (_, c) in parts]).astype(np.int32)
            else:
                rows, cols = np.zeros(0, np.int32), np.zeros(0, np.int32)
            rel = (rows, cols)
            self._relation[vid] = rel
        return rel

    def flush(self) -> int:
        """Hand the blocks of every view that gained computed blocks to the store; returns
        how many views were written (0 without a store). A view's entry keeps the blocks it
        was loaded with for partners this index never met (a verification that meets some of
        a mission's views does not shrink what the mission stored)."""
        if self.store is None or not self._dirty:
            self._dirty.clear()
            return 0
        unmet: dict[int, dict[str, Block]] = {}
        for partner, loaded in self._waiting.items():
            for vid, block in loaded:
                unmet.setdefault(vid, {})[partner] = block
        dirty = sorted(self._dirty)
        for vid in dirty:
            blocks = {**unmet.get(vid, {}), **{self._keys[p]: b for p, b in self._blocks[vid].items()}}
            self.store.save_blocks(self._keys[vid], self.threshold, blocks)
        self._dirty.clear()
        return len(dirty)
