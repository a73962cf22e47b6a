"""The compiled kernels of :mod:`dmarl.features.mih` (numba; imported only through it).

Module-level functions, so that numba's on-disk cache (``cache=True``) finds them again in
the next process instead of compiling them anew (about 3 s here, including numba's import).

Imports: numpy, numba.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np
from numba.core import types
from numba.extending import intrinsic


def _popcount(typingctx: Any, x: Any) -> Any:
    """llvm.ctpop of a uint64: one POPCNT instruction where the CPU has it."""
    sig = types.uint64(types.uint64)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        return builder.ctpop(args[0])

    return sig, codegen


popcount: Any = intrinsic(_popcount)


@numba.njit(cache=True, nogil=True, inline="always")
def key(words: Any, i: int, start: int, b: int) -> Any:
    """Bits start .. start+b-1 of row i (big-endian words: the row's first bit is the
    top bit of its first word once the words are byte-swapped)."""
    w = start // 64
    off = start % 64
    mask = (np.uint64(1) << np.uint64(b)) - np.uint64(1)
    if off + b <= 64:
        v = words[i, w] >> np.uint64(64 - off - b)
    else:
        low = off + b - 64
        v = (words[i, w] << np.uint64(low)) | (words[i, w + 1] >> np.uint64(64 - low))
    return np.int64(v & mask)


@numba.njit(cache=True, nogil=True)
def build(rows: Any, be: Any, m: int, b: int, table: Any, offsets: Any, occupied: Any) -> None:
    n = rows.shape[0]
    nb = 1 << b
    for h in range(m):
        base = h * (nb + 1)
        for i in range(nb + 1):
            offsets[base + i] = 0
        for i in range(n):
            offsets[base + key(be, i, h * b, b) + 1] += 1
        acc = h * n
        for i in range(nb + 1):
            acc += offsets[base + i]
            offsets[base + i] = acc
        # offsets[base + k] is now the end of bucket k - 1, i.e. where bucket k starts
        for i in range(n):
            k = base + key(be, i, h * b, b)
            j = offsets[k]
            for w in range(4):
                table[j, w] = rows[i, w]
            offsets[k] = j + 1
        # each bucket's entry now holds its end: shift back to starts
        for i in range(nb, 0, -1):
            offsets[base + i] = offsets[base + i - 1]
        offsets[base] = h * n
        # one bit a bucket, set where it holds rows (h's bits at h * nb / 64 words)
        wbase = h * (nb >> 6)
        for i in range(nb >> 6):
            occupied[wbase + i] = 0
        for i in range(nb):
            if offsets[base + i + 1] > offsets[base + i]:
                occupied[wbase + (i >> 6)] |= np.uint64(1) << np.uint64(i & 63)


@numba.njit(cache=True, nogil=True)
def query_keys(qbe: Any, m: int, b: int) -> Any:
    out = np.empty((qbe.shape[0], m), np.int64)
    for i in range(qbe.shape[0]):
        for h in range(m):
            out[i, h] = key(qbe, i, h * b, b)
    return out


@numba.njit(cache=True, nogil=True)
def query(
    qrows: Any,
    qkeys: Any,
    m: int,
    b: int,
    masks: Any,
    offsets: Any,
    occupied: Any,
    table: Any,
    threshold: int,
    limit: int,
    seen: Any,
    settled: Any,
) -> None:
    nb = 1 << b
    nf = masks.shape[0]
    keys = np.empty(nf, np.int64)
    los = np.empty(nf, np.int64)
    his = np.empty(nf, np.int64)
    for i in range(qrows.shape[0]):
        q0, q1, q2, q3 = qrows[i, 0], qrows[i, 1], qrows[i, 2], qrows[i, 3]
        found = False
        total = 0
        # table by table, in three passes over the query's buckets (the candidates are then
        # compared in the same order as one pass would, so the answer is the same): first the
        # buckets' bits (the bit sets of all tables fit a core's L2 cache; most probed buckets
        # are empty), gathered without a branch; then the offsets of the occupied ones (which
        # do not fit the cache) in a loop of independent loads, so that the CPU has many cache
        # misses in flight instead of one at a time; then the candidates. 1.7x faster than one
        # pass on an AVX2 EPYC (docs/features.md, eighth round).
        for h in range(m):
            base = h * (nb + 1)
            wbase = h * (nb >> 6)
            qk = qkeys[i, h]
            c = np.int64(0)
            for f in range(nf):
                kk = qk ^ masks[f]
                keys[c] = base + kk
                c += np.int64((occupied[wbase + (kk >> 6)] >> np.uint64(kk & 63)) & np.uint64(1))
            for t in range(c):
                los[t] = offsets[keys[t]]
                his[t] = offsets[keys[t] + 1]
            for t in range(c):
                lo = los[t]
                hi = his[t]
                total += hi - lo
                for j in range(lo, hi):
                    d = (
                        popcount(q0 ^ table[j, 0])
                        + popcount(q1 ^ table[j, 1])
                        + popcount(q2 ^ table[j, 2])
                        + popcount(q3 ^ table[j, 3])
                    )
                    if d <= threshold:
                        found = True
                        break
                if found or total > limit:
                    break
            if found or total > limit:
                break
        seen[i] = found
        settled[i] = found or total <= limit
