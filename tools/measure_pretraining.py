"""What `dmarl pretrain` teaches: the table "Result" of docs/learning.md.

For each setting and seed: pretrain from random start cells as `dmarl pretrain` does (its
defaults: lr 1e-2, 100 episodes per update, baseline ``mean``, the preset's move limit),
then sample 2,000 episodes (the command's closing evaluation, seeded ``seed + 1``) from random
start cells and from the missions' start cell (bottom-left, ``--start -1,0`` at evaluation
only). Prints the share of episodes that cover every cell without an illegal move, per
seed, and the mean episode length from random starts.

    python tools/measure_pretraining.py                 # every row, seeds 0-4 (about 2 min)
    python tools/measure_pretraining.py --rows 3x3 --json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch
from rich.progress import Progress

from dmarl.commands.common import default_max_steps, parse_grid
from dmarl.learning.gridworld import GridWorldConfig
from dmarl.learning.pretrain import PretrainConfig, evaluate_gridworld, pretrain
from dmarl.learning.reinforce import ReinforceConfig

ROWS: dict[str, tuple[str, int, ReinforceConfig]] = {
    "3x3": ("3x3", 10_000, ReinforceConfig()),
    "3x3-none": ("3x3", 10_000, ReinforceConfig(baseline="none")),
    "3x3-lr3e-3": ("3x3", 10_000, ReinforceConfig(lr=3e-3)),
    "2x3": ("2x3", 10_000, ReinforceConfig()),
    "5x5-30k": ("5x5", 30_000, ReinforceConfig()),
    "5x5": ("5x5", 10_000, ReinforceConfig()),
}


def measure(grid: str, episodes: int, rl: ReinforceConfig, seed: int, eval_episodes: int) -> dict[str, float]:
    rows, cols = parse_grid(grid)
    world = GridWorldConfig(rows=rows, cols=cols, max_steps=default_max_steps(rows, cols))
    net = pretrain(PretrainConfig(episodes=episodes, world=world, reinforce=rl, seed=seed)).net
    anywhere = evaluate_gridworld(net, world, eval_episodes, torch.Generator().manual_seed(seed + 1))
    corner = evaluate_gridworld(
        net, dataclasses.replace(world, start=(-1, 0)), eval_episodes, torch.Generator().manual_seed(seed + 1)
    )
    return {
        "random_starts": anywhere.clean_full_rate,
        "mission_start": corner.clean_full_rate,
        "length_random_starts": anywhere.length_mean,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--eval-episodes", type=int, default=2000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    out: dict[str, list[dict[str, float]]] = {}
    with Progress(transient=True) as bar:
        task = bar.add_task("pretraining", total=len(args.rows) * args.seeds)
        for name in args.rows:
            grid, episodes, rl = ROWS[name]
            out[name] = []
            for seed in range(args.seeds):
                out[name].append(measure(grid, episodes, rl, seed, args.eval_episodes))
                bar.advance(task)
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"{'setting':12s} {'random starts (per seed)':40s} {'mission start (per seed)':40s} length")
    for name, runs in out.items():
        rnd = ", ".join(f"{100 * r['random_starts']:.1f}" for r in runs)
        pin = ", ".join(f"{100 * r['mission_start']:.1f}" for r in runs)
        lengths = [r["length_random_starts"] for r in runs]
        print(f"{name:12s} {rnd:40s} {pin:40s} {min(lengths):.1f}-{max(lengths):.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
