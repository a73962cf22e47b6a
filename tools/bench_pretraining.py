"""The paper's pretraining claim in numbers: simulator updates to reach a target return,
pretrained versus from scratch, several seeds each, with 95% intervals.

For every preset and seed: a network pretrained on the grid world (the paper's first stage,
``dmarl pretrain``'s defaults: 10,000 episodes, random starts; seconds) and a fresh one are
trained in the simulator with the same hyper-parameters (``dmarl train``'s defaults) and
the same rollout seeds. "Updates to target" is the first update whose 5-update moving mean
of the batch return reaches the target. A run that never reaches it within ``--updates`` is
censored: counted as ``updates + 1`` in the mean (so the mean is a lower bound) and
reported as such. Intervals: Student-t over seeds.

The targets are 90% and 97% of a reference: the best mean return per drone episode of any
route that never revisits a cell (every joint choice of self-avoiding walks from the
drones' start cells, as long as the episode allows, flown in the simulator and scored by
the same reward): for paper-boxes that is a shortest covering route, for patchy the best
use of the picture budget.

    python tools/bench_pretraining.py                                    # paper-boxes and patchy, 5 seeds
    python tools/bench_pretraining.py --presets patchy --seeds 5 --updates 100 --json
    python tools/bench_pretraining.py --plot runs/pretraining.png        # mean curves, both arms
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import torch
from scipy import stats

from dmarl.config import MissionConfig, preset
from dmarl.learning.gridworld import GridWorldConfig
from dmarl.learning.plots import plot_comparison, updates_to_reach
from dmarl.learning.pretrain import PretrainConfig, pretrain
from dmarl.learning.reinforce import ReinforceConfig
from dmarl.learning.simtrain import SimTrainConfig, new_network, train_in_sim

TARGET_SHARES = (0.90, 0.97)
PRETRAIN_RL = ReinforceConfig(lr=1e-2, gamma=0.95, batch_episodes=100, baseline="mean")
SIM_RL = ReinforceConfig(lr=1e-2, gamma=0.95, batch_episodes=16, baseline="mean")


def interval(values: list[float]) -> tuple[float, float]:
    """Mean and half-width of the 95% Student-t interval."""
    v = np.asarray(values, dtype=np.float64)
    if v.size < 2:
        return float(v.mean()), math.nan
    half = float(stats.t.ppf(0.975, v.size - 1) * v.std(ddof=1) / math.sqrt(v.size))
    return float(v.mean()), half


def _walks(cell: tuple[int, int], length: int, rows: int, cols: int, seen: frozenset) -> list[list[int]]:
    """Every self-avoiding walk of ``length`` moves from ``cell``, as action lists."""
    if length == 0:
        return [[]]
    out = []
    for a, (dr, dc) in enumerate(((0, -1), (0, 1), (-1, 0), (1, 0))):
        nxt = (cell[0] + dr, cell[1] + dc)
        if 0 <= nxt[0] < rows and 0 <= nxt[1] < cols and nxt not in seen:
            out += [[a, *w] for w in _walks(nxt, length - 1, rows, cols, seen | {nxt})]
    return out


def reference_return(cfg: MissionConfig) -> tuple[float, int]:
    """The best mean return per drone episode over every joint choice of self-avoiding walks
    (and how many joint routes were flown)."""
    from dmarl.env import MissionEnv

    rows, cols = cfg.grid.rows, cfg.grid.cols
    moves = rows * cols - 1
    if cfg.episode.max_pictures:
        moves = min(moves, cfg.episode.max_pictures - 1)
    moves = min(moves, cfg.episode.max_steps)
    starts = [d.start_cell(cfg.grid) for d in cfg.drones]
    per_drone = [_walks(s, moves, rows, cols, frozenset({s})) for s in starts]
    env = MissionEnv(cfg)
    best, flown = -math.inf, 0
    for routes in itertools.product(*per_drone):
        env.reset(seed=0)
        total = 0.0
        for k in range(moves):
            acts = {a: routes[i][k] for i, a in enumerate(cfg.agents) if a in env.agents}
            if not acts:
                break
            _, rew, *_ = env.step(acts)
            total += sum(rew.values())
        best = max(best, total / len(cfg.drones))
        flown += 1
    return best, flown


def run(name: str, seeds: int, updates: int, pretrain_episodes: int) -> dict[str, Any]:
    cfg = preset(name)
    rows, cols = cfg.grid.rows, cfg.grid.cols
    reference, routes = reference_return(cfg)
    targets = [round(share * reference, 3) for share in TARGET_SHARES]
    print(
        f"{name}: reference {reference:.3f} (best of {routes} joint routes), targets {targets}",
        file=sys.stderr,
    )
    world = GridWorldConfig(
        rows=rows, cols=cols, max_steps=cfg.episode.max_steps, max_visit=cfg.reward.max_visit
    )
    tc = SimTrainConfig(updates=updates, reinforce=SIM_RL)
    arms: dict[str, list[dict[str, Any]]] = {"pretrained": [], "from scratch": []}
    for s in range(seeds):
        t0 = time.perf_counter()
        pre = pretrain(PretrainConfig(episodes=pretrain_episodes, world=world, reinforce=PRETRAIN_RL, seed=s))
        pre_s = time.perf_counter() - t0
        for label, net in (("pretrained", pre.net), ("from scratch", new_network(cfg, (64,), seed=100 + s))):
            t0 = time.perf_counter()
            res = train_in_sim(
                cfg, SimTrainConfig(updates=updates, reinforce=tc.reinforce, seed=1000 + s), net
            )
            ret = [float(x) for x in res.curves.return_mean]
            reach = [updates_to_reach(ret, t, window=5) for t in targets]
            arms[label].append(
                {
                    "seed": s,
                    "updates_to_target": reach,
                    "return": ret,
                    "length": [float(x) for x in res.curves.length_mean],
                    "new_features": [float(x) for x in res.curves.new_features],
                    "seconds": round(time.perf_counter() - t0, 1),
                    "pretrain_seconds": round(pre_s, 2) if label == "pretrained" else 0.0,
                }
            )
            print(
                f"{name} seed {s} {label:12s} reaches {targets} at updates {reach} "
                f"(first {ret[0]:.2f}, last 5 {np.mean(ret[-5:]):.2f}; {time.perf_counter() - t0:.0f} s)",
                file=sys.stderr,
                flush=True,
            )
    summary: dict[str, Any] = {"reference": reference, "targets": targets, "updates": updates, "seeds": seeds}
    for label, rs in arms.items():
        entry: dict[str, Any] = {
            "first_update_return": interval([r["return"][0] for r in rs]),
            "last5_return": interval([float(np.mean(r["return"][-5:])) for r in rs]),
        }
        for j, target in enumerate(targets):
            reached = [r["updates_to_target"][j] for r in rs]
            mean, half = interval([float(updates + 1 if x is None else x) for x in reached])
            entry[f"target_{j}"] = {
                "target": target,
                "updates_to_target": reached,
                "mean": mean,
                "ci95": half,
                "never_reached": sum(x is None for x in reached),
            }
        summary[label] = entry
    return {"summary": summary, "runs": arms}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["paper-boxes", "patchy"])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--updates", type=int, default=50)
    ap.add_argument("--pretrain-episodes", type=int, default=10_000)
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    ap.add_argument("--out", type=Path, default=None, help="write the full results (every curve) here")
    ap.add_argument(
        "--plot", type=Path, default=None, help="draw the mean curves of both arms (PNG per preset)"
    )
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    results = {}
    for name in args.presets:
        results[name] = run(name, args.seeds, args.updates, args.pretrain_episodes)
        if args.plot is not None:
            runs = results[name]["runs"]
            mean = {
                label: {k: np.mean([r[k] for r in rs], axis=0).tolist() for k in ("return", "length")}
                for label, rs in runs.items()
            }
            curves = {
                label: {"return_mean": m["return"], "length_mean": m["length"]} for label, m in mean.items()
            }
            png = args.plot.with_name(f"{args.plot.stem}_{name}{args.plot.suffix}")
            title = f"{name}: pretrained vs from scratch ({args.seeds} seeds, mean)"
            plot_comparison(curves, png, title, results[name]["summary"]["targets"][0])
            results[name]["plot"] = str(png)
    if args.out is not None:
        args.out.write_text(json.dumps(results, indent=1) + "\n")
    summaries = {k: v["summary"] for k, v in results.items()}
    if args.json:
        print(json.dumps(summaries, indent=1, sort_keys=True))
        return 0
    print(
        f"{'preset':12s} {'arm':13s} {'target':>7s} {'updates to target, mean ± 95% CI':>34s} never  per seed"
    )
    for name, s in summaries.items():
        for label in ("pretrained", "from scratch"):
            for j in range(len(TARGET_SHARES)):
                a = s[label][f"target_{j}"]
                ci = f"{a['mean']:6.1f} ± {a['ci95']:.1f}"
                never, per = a["never_reached"], a["updates_to_target"]
                print(f"{name:12s} {label:13s} {a['target']:7.3f} {ci:>34s} {never:5d}  {per}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
