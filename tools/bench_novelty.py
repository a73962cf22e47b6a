"""Benchmark exact novelty checks: ms per picture of 500 ORB-sized descriptors.

Compares cv2.BFMatcher (k=1), faiss IndexBinaryFlat (k=1 search, range_search; 1 and 2
OpenMP threads), faiss IndexBinaryMultiHash (range_search with dmarl's plan), a plain
blocked faiss.hammings scan, and dmarl's DescriptorDatabase (faiss and numpy backends, 1 and
2 threads, with its multi-index, and scanning only, with and without the probe) on

- random 256-bit descriptors (every query new: no early exit possible);
- a mission-like database of real ORB descriptors: textured faces made of crops of the
  scikit-image photographs, each flown as a 12-step random walk on a 3x3 grid (0.5 m cells at
  3 m, simulator pose jitter), every picture put through check_and_add. Query pictures: a
  revisit of one of the last cells flown, a revisit of one of the first, the very same
  descriptors as an early picture (a re-render), and a face never flown (its textures reuse
  the same photographs, so part of it is already "seen").

First, the known-view lookup inside simulated missions (``--presets``; the match tables of
dmarl.features.views): one episode's pictures checked by the lookup, by the general scan and
by cv2.BFMatcher against the same stored set, twice (tables computed, tables ready).

Every DescriptorDatabase answer is checked against bf_min_distances first. Timings: best of
--reps runs per picture, averaged over the pictures of a set; before each timing the script
waits until other processes leave the CPUs idle (this machine is shared). Run:
``.venv/bin/python tools/bench_novelty.py`` (a few minutes).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import faiss
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import measure_threshold as mt

import dmarl.features.novelty as nv
from dmarl.features import mih
from dmarl.features.cv import bf_min_distances, extract_orb
from dmarl.features.novelty import DescriptorDatabase


def _cpu_busy(dt: float) -> float:
    def read() -> tuple[int, int]:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
        return sum(v), v[3] + v[4]

    t1, i1 = read()
    time.sleep(dt)
    t2, i2 = read()
    return 1.0 - (i2 - i1) / max(1, t2 - t1)


def wait_idle(limit: float = 0.15, max_wait_s: float = 30.0) -> None:
    t0 = time.time()
    while _cpu_busy(0.3) > limit and time.time() - t0 < max_wait_s:
        time.sleep(1.0)


MAX_WAIT_S = [30.0]


def best_ms(f: Callable[[], object], reps: int) -> float:
    wait_idle(max_wait_s=MAX_WAIT_S[0])
    f()
    b = float("inf")
    for _ in range(reps):
        s = time.perf_counter()
        f()
        b = min(b, time.perf_counter() - s)
    return b * 1e3


_PHOTOS: list[np.ndarray] = []


def scene(rng: np.random.Generator) -> np.ndarray:
    """A fresh textured face: a 680x540 canvas of 2x2 rotated, scaled crops of random photos."""
    if not _PHOTOS:
        _PHOTOS.extend(im for _, im in mt.photos())
    canvas = np.zeros((540, 680, 3), np.uint8)
    for r in range(2):
        for c in range(2):
            im = _PHOTOS[int(rng.integers(len(_PHOTOS)))]
            ang = float(rng.choice([0, 90, 180, 270]) + rng.normal(0, 5))
            h, w = im.shape[:2]
            m = cv2.getRotationMatrix2D((w / 2, h / 2), ang, float(rng.uniform(0.7, 1.6)))
            m[:, 2] += (170 - w / 2, 135 - h / 2)
            tile = cv2.warpAffine(im, m, (340, 270), borderMode=cv2.BORDER_REFLECT)
            canvas[r * 270 : (r + 1) * 270, c * 340 : (c + 1) * 340] = tile
    return canvas


def view(rng: np.random.Generator, canvas: np.ndarray, cell: tuple[int, int]) -> np.ndarray:
    """ORB descriptors of a jittered 512x384 view from cell (row, col) in -1..1."""
    hom = mt.view_homography((384, 512), rng, "revisit", 45.0)
    step = 0.5 / 3 * 0.9 * 512  # 0.5 m cells at 3 m, fx = 0.9 * width
    shift = np.array([[1, 0, -(84 + cell[1] * step)], [0, 1, -(78 + cell[0] * step)], [0, 0, 1.0]])
    picture = np.asarray(cv2.warpPerspective(canvas, hom @ shift, (512, 384)), np.uint8)
    return extract_orb(picture, 500)[1]


def mission_database(
    rng: np.random.Generator, target: int, threshold: int
) -> tuple[np.ndarray, dict[str, list[np.ndarray]]]:
    db = DescriptorDatabase(threshold)
    scenes: list[np.ndarray] = []
    flown: list[tuple[int, tuple[int, int], np.ndarray]] = []
    while len(db) < target:
        scenes.append(scene(rng))
        cell = (1, -1)
        for _ in range(12):
            d = view(rng, scenes[-1], cell)
            db.check_and_add(d)
            flown.append((len(scenes) - 1, cell, d))
            if len(db) >= target:
                break
            dr, dc = [(0, 1), (0, -1), (1, 0), (-1, 0)][int(rng.integers(4))]
            cell = (min(1, max(-1, cell[0] + dr)), min(1, max(-1, cell[1] + dc)))
    print(
        f"# M={target} T={threshold}: {len(flown)} pictures of {len(scenes)} faces",
        file=sys.stderr,
        flush=True,
    )
    stored = db.descriptors()[:target].copy()
    queries = {
        "revisit, recent cell": [view(rng, scenes[s], c) for s, c, _ in flown[-3:]],
        "revisit, first cells": [view(rng, scenes[s], c) for s, c, _ in flown[:3]],
        "re-render of an early picture": [d for _, _, d in flown[1:4]],
        "face never flown": [view(rng, scene(rng), (0, 0)) for _ in range(3)],
    }
    return stored, queries


BUILD_S: dict[str, float] = {}
"""Seconds of the first is_new of each DescriptorDatabase (the multi-index is built there)."""


def methods(db: np.ndarray, threshold: int) -> dict[str, Callable[[np.ndarray], object]]:
    out: dict[str, Callable[[np.ndarray], object]] = {}
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    out["cv2.BFMatcher NORM_HAMMING k=1"] = lambda q: bf.match(q, db)
    index = faiss.IndexBinaryFlat(256)
    index.add(db)

    def omp(th: int, f: Callable[[np.ndarray], object]) -> Callable[[np.ndarray], object]:
        def g(q: np.ndarray) -> object:
            faiss.omp_set_num_threads(th)
            return f(q)

        return g

    out["faiss IndexBinaryFlat search k=1, 1 thread"] = omp(1, lambda q: index.search(q, 1))
    out["faiss IndexBinaryFlat search k=1, 2 threads"] = omp(2, lambda q: index.search(q, 1))
    out["faiss IndexBinaryFlat range_search, 2 threads"] = omp(
        2, lambda q: index.range_search(q, threshold + 1)
    )
    scratch = np.empty(500 * 2048, np.int32)

    def full_scan(q: np.ndarray) -> object:
        return [nv._faiss_min_distances(q, db[s : s + 2048], scratch) for s in range(0, len(db), 2048)]

    out["faiss.hammings blocks, full scan, 1 thread"] = full_scan
    p = mih.plan(threshold, len(db))
    if p is not None:  # faiss's own multi-index hashing with dmarl's plan (exact: same bound)
        multi = faiss.IndexBinaryMultiHash(256, p.substrings, p.key_bits)
        multi.nflip = p.radius
        multi.add(db)
        out["faiss IndexBinaryMultiHash range_search, 2 threads"] = omp(
            2, lambda q: multi.range_search(q, threshold + 1)
        )
    for backend, threads in (("faiss", 1), ("faiss", 2), ("numpy", 2)):
        d = DescriptorDatabase(threshold, backend=backend, threads=threads)  # type: ignore[arg-type]
        d.add(db)
        t = time.perf_counter()
        d.is_new(db[:1])  # builds the multi-index (where it is used): timed apart
        BUILD_S[f"{backend}, {threads}"] = time.perf_counter() - t
        out[f"DescriptorDatabase {backend}, {threads} thread{'s' if threads > 1 else ''}"] = d.is_new
    scan_only = DescriptorDatabase(threshold, threads=2, multi_index=False)
    scan_only.add(db)
    out["DescriptorDatabase faiss, 2 threads, scan only (no multi-index)"] = scan_only.is_new
    d2 = DescriptorDatabase(threshold, threads=2, multi_index=False)
    d2.add(db)

    def no_probe(q: np.ndarray) -> object:
        saved = nv._PROBE_MIN_BLOCKS
        nv._PROBE_MIN_BLOCKS = 1 << 30
        try:
            return d2.is_new(q)
        finally:
            nv._PROBE_MIN_BLOCKS = saved

    out["DescriptorDatabase faiss, 2 threads, scan only, no probe"] = no_probe
    return out


def known_views(preset_name: str, seed: int) -> dict[str, Any]:
    """A simulated mission's pictures checked three ways, each against the same stored set:
    the known-view lookup (DescriptorDatabase with the env's view index), the general scan
    (no views) and cv2.BFMatcher. Two passes over one episode's pictures: the first
    computes the match tables it needs (or reads them from the view store), the second finds
    them ready. Every mask is checked against BFMatcher."""
    from dmarl.config import preset
    from dmarl.env import MissionEnv
    from dmarl.learning.policies import load_policy
    from dmarl.mission import Mission

    cfg = preset(preset_name).replace(seed=seed)
    env = MissionEnv(cfg)
    pictures: list[tuple[str, np.ndarray]] = []
    original = env._capture

    def capture(agent: str):  # type: ignore[no-untyped-def]
        cap = original(agent)
        pic_view = env.links[agent].views.shot(env.links[agent].face, cap.cell, cap.variant).key  # type: ignore[attr-defined]
        pictures.append((pic_view, cap.descriptors))
        return cap

    env._capture = capture  # type: ignore[method-assign]
    Mission(cfg, load_policy("random", cfg), env=env).run(1)
    t = cfg.reward.hamming_threshold
    index = env.views
    assert index is not None
    out: dict[str, Any] = {"preset": preset_name, "pictures": len(pictures), "views": len(index)}
    for name in ("first pass", "tables ready"):
        known = DescriptorDatabase(t, views=index)
        plain = DescriptorDatabase(t, threads=2)
        tk, tg, tb = [], [], []
        for key, d in pictures:
            vid = index.register(key, d)
            stored = plain.descriptors().copy()
            s = time.perf_counter()
            mk = known.check_and_add(d, vid)
            tk.append(time.perf_counter() - s)
            s = time.perf_counter()
            mg = plain.check_and_add(d)
            tg.append(time.perf_counter() - s)
            s = time.perf_counter()
            ref = bf_min_distances(d, stored) > t
            tb.append(time.perf_counter() - s)
            assert np.array_equal(mk, ref) and np.array_equal(mg, ref)
        out[name] = {
            "stored_at_end": len(known),
            "known_view_ms_median": round(1e3 * float(np.median(tk)), 3),
            "known_view_ms_mean": round(1e3 * float(np.mean(tk)), 3),
            "general_ms_median": round(1e3 * float(np.median(tg)), 3),
            "bfmatcher_ms_median": round(1e3 * float(np.median(tb)), 3),
            "speedup_vs_bf_median": round(float(np.median(tb)) / max(float(np.median(tk)), 1e-9), 1),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="*", default=[10_000, 100_000])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--presets", nargs="*", default=["paper-boxes", "house"], help="known-view missions")
    ap.add_argument(
        "--json", action="store_true", help="print every figure as JSON (the progress lines go to stderr)"
    )
    ap.add_argument("--max-wait", type=float, default=30.0, help="seconds to wait for idle CPUs per timing")
    args = ap.parse_args()
    MAX_WAIT_S[0] = args.max_wait
    text = sys.stderr if args.json else sys.stdout  # stdout holds the JSON alone
    rng = np.random.default_rng(args.seed)
    results: dict[str, Any] = {"load_average": os.getloadavg(), "tables": [], "known_views": []}
    for name in args.presets:
        kv = known_views(name, args.seed)
        results["known_views"].append(kv)
        print(f"\nknown views, {name}: {kv['pictures']} pictures of {kv['views']} views, exact", file=text)
        for phase in ("first pass", "tables ready"):
            r = kv[phase]
            print(
                f"  {phase:13s} stored {r['stored_at_end']:6d}"
                f"  known-view {r['known_view_ms_median']:7.3f} ms"
                f"  general {r['general_ms_median']:7.2f} ms  BFMatcher {r['bfmatcher_ms_median']:7.2f} ms"
                f"  ({r['speedup_vs_bf_median']}x vs BFMatcher, medians per picture)",
                file=text,
                flush=True,
            )
    for m in args.sizes:
        sets: dict[str, tuple[int, np.ndarray, dict[str, list[np.ndarray]]]] = {}
        rand_q = [rng.integers(0, 256, (500, 32), dtype=np.uint8) for _ in range(2)]
        sets["random"] = (64, rng.integers(0, 256, (m, 32), dtype=np.uint8), {"random": rand_q})
        for t in (40, 64):
            if t == 64 and m > 20_000:
                continue  # a T=64 database saturates: 100k stored takes ~15k pictures
            sets[f"mission, T={t}"] = (t, *mission_database(rng, m, t))
        for name, (t, db, qsets) in sets.items():
            ms = methods(db, t)
            p = mih.plan(t, len(db))
            build = ", ".join(f"{k} {1e3 * v:.0f} ms" for k, v in BUILD_S.items())
            print(f"\nM={m} {name}: multi-index {p} (first query, which builds it: {build})", file=text)
            for qs in qsets.values():
                for q in qs:
                    ref = bf_min_distances(q, db) > t
                    for k, f in ms.items():
                        if k.startswith("DescriptorDatabase"):
                            assert np.array_equal(np.asarray(f(q)), ref), k
            for qname, qs in qsets.items():
                new = np.mean([np.mean(bf_min_distances(q, db) > t) for q in qs])
                print(
                    f"\nM={m} {name}, queries: {qname} ({len(qs)} pictures, new share {new:.2f})", file=text
                )
                row: dict[str, Any] = {
                    "M": m,
                    "database": name,
                    "queries": qname,
                    "new": round(float(new), 3),
                }
                for k, f in ms.items():
                    reps = 2 if "numpy" in k else args.reps
                    ms_per = np.mean([best_ms(lambda f=f, q=q: f(q), reps) for q in qs])
                    row[k] = round(float(ms_per), 3)
                    print(f"  {k:50s} {ms_per:8.2f} ms", file=text, flush=True)
                results["tables"].append(row)
    if args.json:
        print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
