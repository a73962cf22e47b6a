"""The compiled kernels of :mod:`dmarl.features.mih` (numba; imported only through it).

Module-level functions, so that numba's on-disk cache (``cache=True``) finds them again in
the next process instead of compiling them anew (about 3 s here, including numba's import).

Imports: numpy, numba (and its llvmlite, for the prefetch intrinsic).
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np
from llvmlite import ir
from numba.core import cgutils, types
from numba.extending import intrinsic


def _popcount(typingctx: Any, x: Any) -> Any:
    """llvm.ctpop of a uint64: one POPCNT instruction where the CPU has it."""
    sig = types.uint64(types.uint64)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        return builder.ctpop(args[0])

    return sig, codegen


popcount: Any = intrinsic(_popcount)

_cg: Any = cgutils  # numba's code-generation helpers (untyped)


def _prefetch(typingctx: Any, arr: Any, i: Any) -> Any:
    """llvm.prefetch of ``arr[i, 0, ...]`` (read, kept in every cache level): a hint, no
    load; it changes no value. Declared unmangled (LLVM upgrades the name to the pointer
    type of its version: tried with LLVM 14 and 22)."""
    sig = types.void(arr, i)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        zero = context.get_constant(types.intp, 0)
        index = [context.cast(builder, args[1], signature.args[1], types.intp)] + [zero] * (aryty.ndim - 1)
        ptr = _cg.get_item_pointer(context, builder, aryty, ary, index)
        i8p = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fnty = ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32])
        fn = _cg.get_or_insert_function(builder.module, fnty, "llvm.prefetch")
        builder.call(fn, [builder.bitcast(ptr, i8p), i32(0), i32(3), i32(1)])
        return context.get_dummy_value()

    return sig, codegen


prefetch: Any = intrinsic(_prefetch)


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
    nq = qrows.shape[0]
    keys = np.empty(nf, np.int64)
    los = np.empty(nf, np.int64)
    his = np.empty(nf, np.int64)
    total = np.zeros(nq, np.int64)
    live = np.arange(nq)  # the queries neither seen nor over the limit yet
    n_live = nq
    for i in range(nq):
        seen[i] = False
    # Table by table over all the queries still open (table-major: one table's bit set,
    # offsets and rows at a time, a twelfth of the index, instead of every table for each
    # query; 1.06-1.10x here, docs/features.md). Each query still meets its candidates in the
    # one-pass order (tables in order, then its probed buckets in order), so `seen`, `settled`
    # and the count behind them are those of a query answered alone. Within a table, three
    # passes over the query's buckets: their bits (gathered without a branch), the offsets
    # of the occupied ones (independent loads: many cache misses in flight) with a prefetch
    # of each bucket's first row, the candidates.
    for h in range(m):
        base = h * (nb + 1)
        wbase = h * (nb >> 6)
        kept = 0
        for s in range(n_live):
            i = live[s]
            q0, q1, q2, q3 = qrows[i, 0], qrows[i, 1], qrows[i, 2], qrows[i, 3]
            qk = qkeys[i, h]
            count = total[i]
            found = False
            c = np.int64(0)
            for f in range(nf):
                kk = qk ^ masks[f]
                keys[c] = base + kk
                c += np.int64((occupied[wbase + (kk >> 6)] >> np.uint64(kk & 63)) & np.uint64(1))
            for t in range(c):
                lo = offsets[keys[t]]
                los[t] = lo
                his[t] = offsets[keys[t] + 1]
                # the bucket's first row is asked for now: the next pass's branches (bucket
                # sizes, the early exits) are mispredicted often, and each misprediction
                # would otherwise drop the row reads in flight (1.25-1.42x here)
                prefetch(table, lo)
            for t in range(c):
                lo = los[t]
                hi = his[t]
                count += hi - lo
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
                if found or count > limit:
                    break
            total[i] = count
            if found:
                seen[i] = True
            elif count <= limit:
                live[kept] = i
                kept += 1
        n_live = kept
    for i in range(nq):
        settled[i] = seen[i] or total[i] <= limit
