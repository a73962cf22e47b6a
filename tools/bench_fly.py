"""Benchmark of `dmarl fly`: drone-steps per second with and without recording, and the
novelty check against cv2.BFMatcher on the same descriptors.

    .venv/bin/python tools/bench_fly.py [--preset paper-boxes] [--repeats 5] [--json]

Each mission run builds a fresh environment (so renders and features are computed as in a
real `dmarl fly`), flies with the sweep policy, and is timed without the scene set-up.
Runs with and without recording alternate; the figures are medians.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from dmarl.config import preset
from dmarl.env import MissionEnv
from dmarl.features import cv
from dmarl.features.novelty import DescriptorDatabase
from dmarl.learning.policies import load_policy
from dmarl.log.mcap_io import RecordingWriter
from dmarl.mission import Mission, recording_metadata


class TimedSink:
    """The recorder, with the time spent inside it added up (the direct cost of recording)."""

    def __init__(self, writer: RecordingWriter) -> None:
        self.writer = writer
        self.seconds = 0.0

    def write(self, event: object) -> None:
        t = time.perf_counter()
        self.writer.write(event)  # type: ignore[arg-type]
        self.seconds += time.perf_counter() - t

    def flush_step(self) -> None:
        t = time.perf_counter()
        self.writer.flush_step()
        self.seconds += time.perf_counter() - t


def fly_once(preset_name: str, record: bool, episodes: int, tmp: Path, i: int) -> tuple[float, int, float]:
    """(wall seconds of the mission, drone-steps, seconds spent inside the recorder)."""
    cfg = preset(preset_name)
    policy = load_policy("sweep", cfg)
    env = MissionEnv(cfg)
    if record:
        path = tmp / f"bench_{i}.mcap"
        with RecordingWriter(path, recording_metadata(cfg, policy)) as writer:
            sink = TimedSink(writer)
            t = time.perf_counter()
            result = Mission(cfg, policy, sink=sink, env=env).run(episodes)
            dt = time.perf_counter() - t
        path.unlink()
        return dt, result.steps, sink.seconds
    t = time.perf_counter()
    result = Mission(cfg, policy, sink=None, env=env).run(episodes)
    dt = time.perf_counter() - t
    return dt, result.steps, 0.0


def realistic_descriptors(n: int, rng: np.random.Generator) -> np.ndarray:
    """ORB descriptors of rendered pictures of the simulated scene, topped up with random
    ones (a real database mixes near-duplicates and unrelated descriptors)."""
    from dmarl.world.render import ViewCache
    from dmarl.world.scene import build_scene

    cfg = preset("paper-boxes")
    views = ViewCache(cfg, build_scene(cfg))
    out = []
    for face in ("+x", "+y"):
        for r in range(3):
            for c in range(3):
                img, _ = views.get(face, (r, c), 0)
                out.append(cv.extract_orb(img, 500)[1])
    real = np.concatenate(out)
    extra = rng.integers(0, 256, size=(max(0, n - len(real)), 32), dtype=np.uint8)
    return np.concatenate([real, extra])[:n]


def bench_novelty(
    db_size: int, query: np.ndarray, data: np.ndarray, threshold: int, repeats: int
) -> tuple[float, float, bool]:
    db = DescriptorDatabase(threshold)
    db.add(data[:db_size])
    ours, theirs = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        mask = db.is_new(query)
        ours.append(time.perf_counter() - t)
        t = time.perf_counter()
        dmin = cv.bf_min_distances(query, data[:db_size])
        theirs.append(time.perf_counter() - t)
    exact = bool(np.array_equal(mask, dmin > threshold))
    return 1000 * statistics.median(ours), 1000 * statistics.median(theirs), exact


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="paper-boxes")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    rec_t, norec_t, inside = [], [], []
    steps = 0
    with tempfile.TemporaryDirectory() as d:
        for i in range(args.repeats):
            dt, steps, _ = fly_once(args.preset, False, args.episodes, Path(d), i)
            norec_t.append(dt)
            dt, steps, rec_s = fly_once(args.preset, True, args.episodes, Path(d), i)
            rec_t.append(dt)
            inside.append(rec_s / dt)
    sps = steps / statistics.median(rec_t)
    sps_no = steps / statistics.median(norec_t)

    rng = np.random.default_rng(0)
    threshold = preset(args.preset).reward.hamming_threshold
    data = realistic_descriptors(100_000, rng)
    # a new picture's descriptors: half near-duplicates of stored ones, half unrelated
    near = data[rng.integers(0, 9000, 250)].copy()
    flips = rng.integers(0, 256, size=(250, 20))
    for row, bits in enumerate(flips):
        for b in bits:
            near[row, b // 8] ^= np.uint8(1 << (b % 8))
    query = np.concatenate([near, rng.integers(0, 256, size=(250, 32), dtype=np.uint8)])
    n10, b10, e10 = bench_novelty(10_000, query, data, threshold, 7)
    n100, b100, e100 = bench_novelty(100_000, query, data, threshold, 7)

    out = {
        "preset": args.preset,
        "drone_steps": steps,
        "steps_per_s": round(sps, 2),
        "steps_per_s_no_record": round(sps_no, 2),
        "recording_overhead_pct": round(100 * (statistics.median(rec_t) / statistics.median(norec_t) - 1), 2),
        "recording_share_pct": round(100 * statistics.median(inside), 2),
        "novelty_ms_10k": round(n10, 2),
        "bfmatcher_ms_10k": round(b10, 2),
        "novelty_ms_100k": round(n100, 2),
        "bfmatcher_ms_100k": round(b100, 2),
        "speedup_100k": round(b100 / n100, 2),
        "novelty_exact": e10 and e100,
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return
    print(f"mission {args.preset}: {steps} drone-steps per run, median of {args.repeats} runs each")
    print(f"  with recording    {out['steps_per_s']:8.2f} drone-steps/s")
    print(f"  without recording {out['steps_per_s_no_record']:8.2f} drone-steps/s")
    print(f"  recording overhead {out['recording_overhead_pct']:+.2f} % (wall-clock difference, noisy)")
    print(f"  time inside the recorder {out['recording_share_pct']:.2f} % of the mission (target <= 5 %)")
    print(
        f"novelty check, 500 descriptors per picture (threshold {threshold}), exact: {out['novelty_exact']}"
    )
    print(f"  db 10k : dmarl {n10:7.2f} ms   cv2.BFMatcher {b10:7.2f} ms   ({b10 / n10:.1f}x)")
    print(
        f"  db 100k: dmarl {n100:7.2f} ms   cv2.BFMatcher {b100:7.2f} ms   ({b100 / n100:.1f}x, target >= 5x)"
    )


if __name__ == "__main__":
    main()
