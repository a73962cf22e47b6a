"""Benchmark pretraining: the vectorised grid world against a plain per-step Python loop.

Both run the same algorithm (``dmarl.learning.pretrain.pretrain`` and ``pretrain_naive``:
same network, reward, batch size, optimiser arithmetic and update) for the same number of
episodes, side by side; each is then checked with the same sampled evaluation, so the
speed-up is not bought with worse learning. Their times exclude one-time costs (a
one-update warm-up runs first); ``pretrain_fresh_process_s`` is ``pretrain`` in a new
process, as `dmarl pretrain` reports it ("in X s"), first-use costs included: the median of
``--fresh-repeats`` new processes (one process is one draw of a shared machine's speed; all
of them are in ``pretrain_fresh_process_s_all``).

    python tools/bench_train.py                 # 10,000 episodes on 3x3
    python tools/bench_train.py --grid 5x5 --episodes 30000 --naive-episodes 3000 --json

With ``--naive-episodes`` smaller than ``--episodes`` the naive time is measured on that many
episodes and scaled linearly (said so in the output).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch

from dmarl.commands.common import default_max_steps, parse_grid
from dmarl.learning.gridworld import GridWorldConfig
from dmarl.learning.pretrain import PretrainConfig, evaluate_gridworld, pretrain, pretrain_naive
from dmarl.learning.reinforce import ReinforceConfig


def fresh_process_s(grid: str, episodes: int, batch: int, lr: float, seed: int, threads: int) -> float:
    """Seconds of ``pretrain`` in a new process, measured around the call as `dmarl pretrain`
    reports them ("in X s"): first-use costs included, interpreter start and imports not."""
    code = (
        "import sys, time, torch\n"
        "from dmarl.commands.common import default_max_steps, parse_grid\n"
        "from dmarl.learning.gridworld import GridWorldConfig\n"
        "from dmarl.learning.pretrain import PretrainConfig, pretrain\n"
        "from dmarl.learning.reinforce import ReinforceConfig\n"
        "g, n, b, lr, seed, th = sys.argv[1], *map(float, sys.argv[2:])\n"
        "torch.set_num_threads(int(th))\n"
        "r, c = parse_grid(g)\n"
        "w = GridWorldConfig(rows=r, cols=c, max_steps=default_max_steps(r, c))\n"
        "cfg = PretrainConfig(episodes=int(n), world=w, seed=int(seed),\n"
        "    reinforce=ReinforceConfig(lr=lr, baseline='mean', batch_episodes=int(b)))\n"
        "t = time.perf_counter(); pretrain(cfg); print(time.perf_counter() - t)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, grid, str(episodes), str(batch), str(lr), str(seed), str(threads)],
        check=True,
        capture_output=True,
        text=True,
    )
    return float(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grid", default="3x3")
    ap.add_argument("--episodes", type=int, default=10_000)
    ap.add_argument(
        "--naive-episodes", type=int, default=None, help="episodes of the naive run (default: --episodes)"
    )
    ap.add_argument("--batch-episodes", type=int, default=100)
    ap.add_argument("--lr", type=float, default=1e-2)
    ap.add_argument("--repeats", type=int, default=3, help="vectorised runs; the fastest is reported")
    ap.add_argument(
        "--fresh-repeats", type=int, default=5, help="new processes timed; the median is reported"
    )
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    torch.set_num_threads(args.threads)
    rows, cols = parse_grid(args.grid)
    world = GridWorldConfig(rows=rows, cols=cols, max_steps=default_max_steps(rows, cols))
    rl = ReinforceConfig(lr=args.lr, baseline="mean", batch_episodes=args.batch_episodes)

    def config(episodes: int) -> PretrainConfig:
        return PretrainConfig(episodes=episodes, world=world, reinforce=rl, seed=args.seed)

    fresh_all = [
        fresh_process_s(args.grid, args.episodes, args.batch_episodes, args.lr, args.seed, args.threads)
        for _ in range(max(1, args.fresh_repeats))
    ]
    fresh = statistics.median(fresh_all)
    pretrain(config(args.batch_episodes))  # warm-up: imports and first-call allocations
    vec_times = []
    for _ in range(max(1, args.repeats)):
        t0 = time.perf_counter()
        vec = pretrain(config(args.episodes))
        vec_times.append(time.perf_counter() - t0)
    naive_eps = args.naive_episodes or args.episodes
    t0 = time.perf_counter()
    naive = pretrain_naive(config(naive_eps))
    naive_time = time.perf_counter() - t0
    naive_scaled = naive_time * args.episodes / naive_eps

    ev_gen = lambda: torch.Generator().manual_seed(args.seed + 1)  # noqa: E731
    vec_eval = evaluate_gridworld(vec.net, world, 2000, ev_gen())
    naive_eval = evaluate_gridworld(naive.net, world, 2000, ev_gen())
    vec_s = min(vec_times)
    report = {
        "grid": f"{rows}x{cols}",
        "max_steps": world.max_steps,
        "episodes": args.episodes,
        "batch_episodes": args.batch_episodes,
        "threads": args.threads,
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "pretrain_fresh_process_s": round(fresh, 3),
        "pretrain_fresh_process_s_all": [round(t, 3) for t in fresh_all],
        "vectorised_s": round(vec_s, 3),
        "vectorised_s_all": [round(t, 3) for t in vec_times],
        "vectorised_episodes_per_s": round(args.episodes / vec_s),
        "naive_episodes": naive_eps,
        "naive_s": round(naive_time, 3),
        "naive_s_for_episodes": round(naive_scaled, 3),
        "naive_scaled": naive_eps != args.episodes,
        "naive_episodes_per_s": round(naive_eps / naive_time),
        "speedup": round(naive_scaled / vec_s, 1),
        "vectorised_clean_full_rate": round(vec_eval.clean_full_rate, 4),
        "naive_clean_full_rate": round(naive_eval.clean_full_rate, 4),
    }
    if args.json:
        print(json.dumps(report, indent=1))
        return 0
    scaled = f" (measured on {naive_eps}, scaled)" if report["naive_scaled"] else ""
    print(
        f"pretraining {report['grid']} (max_steps {world.max_steps}), {args.episodes} episodes, "
        f"batch {args.batch_episodes}, {args.threads} thread(s)"
    )
    print(f"  {'':12s} {'seconds':>9s} {'episodes/s':>11s} {'full coverage, no illegal move':>32s}")
    print(
        f"  {'vectorised':12s} {vec_s:9.2f} {report['vectorised_episodes_per_s']:11d} "
        f"{vec_eval.clean_full_rate:31.1%}"
    )
    print(
        f"  {'naive loop':12s} {naive_scaled:9.2f} {report['naive_episodes_per_s']:11d} "
        f"{naive_eval.clean_full_rate:31.1%}{scaled}"
    )
    print(f"  speed-up {report['speedup']}x (vectorised runs: {', '.join(f'{t:.2f}' for t in vec_times)} s)")
    print(
        f"  pretrain() in a fresh process, as `dmarl pretrain` reports it: {fresh:.2f} s, median of "
        f"{len(fresh_all)} ({min(fresh_all):.2f}-{max(fresh_all):.2f}) (target <= 0.5 s); "
        f"load average {report['load_average'][0]}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
