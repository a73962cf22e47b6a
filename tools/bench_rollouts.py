"""Rollout engines: mission episodes per second for 1, 2 and 4 workers, in processes and on Ray.

The same seeded rollouts (``dmarl evaluate``'s: one mission of one episode per task, the
shipped policy for the preset) are flown on every engine and worker count, and the reports
are checked to be identical (the engines must not change results). Every engine is warmed
up first on the same tasks (worker start, scene and view caches), then timed; the table
gives the median of ``--repeats`` timed runs, episodes per second and the speed-up over one
worker in this process.

    python tools/bench_rollouts.py                              # paper-boxes, 64 episodes
    python tools/bench_rollouts.py --preset tiny --episodes 200 --workers 1 2 4 --json

A local engine runs no more workers than the machine has CPUs (``dmarl.parallel.local_workers``):
the ``runs`` column gives how many ran, the table's head how many CPUs there were.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dmarl.config import preset
from dmarl.learning.evaluate import evaluate
from dmarl.learning.policies import policy_spec
from dmarl.parallel import Engine, local_workers, ray_shutdown


def timed(
    cfg: Any, name: str, data: bytes | None, episodes: int, engine: Engine, workers: int, repeats: int
) -> tuple[float, dict[str, Any]]:
    evaluate(cfg, name, data, episodes, 0, engine=engine, workers=workers)  # warm-up
    times, report = [], {}
    for _ in range(repeats):
        t0 = time.perf_counter()
        report = evaluate(cfg, name, data, episodes, 0, engine=engine, workers=workers).to_dict()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="paper-boxes")
    ap.add_argument("--policy", default="default")
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--engines", nargs="+", default=["process", "ray"], choices=["process", "ray"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    cfg = preset(args.preset)
    name, data = policy_spec(args.policy, cfg)
    base_s, base = timed(cfg, name, data, args.episodes, "process", 1, args.repeats)
    rows = [{"engine": "process", "workers": 1, "runs": 1, "seconds": base_s, "same_results": True}]
    for engine in args.engines:
        for w in args.workers:
            if engine == "process" and w == 1:
                continue
            s, rep = timed(cfg, name, data, args.episodes, engine, w, args.repeats)  # type: ignore[arg-type]
            runs = w if engine == "ray" and os.environ.get("RAY_ADDRESS") else local_workers(w)
            same = rep == base
            rows.append({"engine": engine, "workers": w, "runs": runs, "seconds": s, "same_results": same})
    ray_shutdown()
    for r in rows:
        r["episodes_per_s"] = args.episodes / r["seconds"]
        r["speedup"] = base_s / r["seconds"]
    out = {
        "preset": args.preset,
        "policy": name,
        "episodes": args.episodes,
        "cpus": os.cpu_count(),
        "rows": rows,
    }
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        cpus, n = os.cpu_count(), args.episodes
        print(f"{args.preset}, {n} episodes of {name}, {cpus} CPUs; median of {args.repeats}")
        head = ("engine", "workers", "runs", "seconds", "episodes/s", "speed-up")
        print(f"{head[0]:8s} {head[1]:>7s} {head[2]:>4s} {head[3]:>8s} {head[4]:>11s} {head[5]:>9s}", end="")
        print("  same results")
        for r in rows:
            print(
                f"{r['engine']:8s} {r['workers']:7d} {r['runs']:4d} {r['seconds']:8.2f} "
                f"{r['episodes_per_s']:11.1f} "
                f"{r['speedup']:8.2f}x  {r['same_results']}"
            )
    return 0 if all(r["same_results"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
