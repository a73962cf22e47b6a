"""Make the trained policies that ship in the package (dmarl/data/policy_*.safetensors).

For each preset: pretrain on the grid world (the paper's first stage, seconds), then train
in the simulator with pictures and the default objective (the second stage), then evaluate
the result next to the baselines (sweep, greedy, random) on seeded episodes and write the
checkpoint into dmarl/data/: ``policy_RxC`` for the generic coverage policy of a grid size
(paper-boxes 3x3, tiny 2x3, house 5x5), ``policy_PRESET`` for a preset whose object the
policy has learned (patchy). ``load_policy("default", cfg)`` looks for the preset's file,
then the grid's. Everything is seeded and single-threaded, so a rerun with the same code
makes the same bytes (the report holds each checkpoint's SHA-256); the shipped files predate
the numpy grid world (5a9f67c) and pretraining's numpy update (6d43d51), so a rerun today
makes other weights (docs/learning.md).

    python tools/make_default_policy.py                        # paper-boxes, patchy, tiny
    python tools/make_default_policy.py --presets house        # 5x5 (slow: 400 renders first)

Outputs (report, curves, pictures) go to ``--out-dir`` (default runs/default_policy/); only
the checkpoints go to dmarl/data/. The pretrained-versus-scratch comparison is
tools/bench_pretraining.py.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch

from dmarl.config import MissionConfig, preset
from dmarl.learning import checkpoint as ck
from dmarl.learning.artifacts import save_run
from dmarl.learning.evaluate import evaluate
from dmarl.learning.gridworld import GridWorldConfig
from dmarl.learning.policies import NetworkPolicy, load_policy, policy_spec
from dmarl.learning.pretrain import PretrainConfig, evaluate_gridworld, pretrain
from dmarl.learning.reinforce import ReinforceConfig
from dmarl.learning.simtrain import SimTrainConfig, train_in_sim

DATA = Path(__file__).resolve().parents[1] / "dmarl" / "data"


@dataclass(frozen=True)
class Recipe:
    pretrain_episodes: int
    """Grid-world episodes (measured: 10k suffice for 3x3 and 2x3, 5x5 needs ~30k)."""
    sim_updates: int
    """Simulator updates after pretraining."""
    file: str
    """Name of the shipped checkpoint."""
    sim_lr: float
    """Learning rate of the simulator stage. The grid-size policies keep 1e-3: they must
    still cover from any start cell (a mission config may move the start), and 20 updates
    at 1e-2 from the preset's one start cell took the paper-boxes policy's share of clean
    full coverage from random starts from 99.9% to 26% (measured). The patchy policy learns
    its object from its start cell at 1e-2."""


RECIPES: dict[str, Recipe] = {
    "paper-boxes": Recipe(20_000, 20, "policy_3x3.safetensors", 1e-3),
    "patchy": Recipe(20_000, 40, "policy_patchy.safetensors", 1e-2),
    "tiny": Recipe(10_000, 20, "policy_2x3.safetensors", 1e-3),
    "house": Recipe(30_000, 5, "policy_5x5.safetensors", 1e-3),
}

PRETRAIN_RL = ReinforceConfig(lr=1e-2, gamma=0.95, batch_episodes=100, baseline="mean")


def log(msg: str) -> None:
    print(msg, flush=True)


def pretrained(cfg: MissionConfig, recipe: Recipe, seed: int) -> tuple[Any, dict[str, Any]]:
    rows, cols = cfg.grid.rows, cfg.grid.cols
    world = GridWorldConfig(
        rows=rows, cols=cols, max_steps=cfg.episode.max_steps, max_visit=cfg.reward.max_visit
    )
    pc = PretrainConfig(episodes=recipe.pretrain_episodes, world=world, reinforce=PRETRAIN_RL, seed=seed)
    t0 = time.perf_counter()
    result = pretrain(pc)
    seconds = time.perf_counter() - t0
    gen = torch.Generator().manual_seed(seed + 1)
    ev_random = evaluate_gridworld(result.net, world, 2000, gen)
    start = cfg.drones[0].start_cell(cfg.grid)
    ev_fixed = evaluate_gridworld(result.net, dataclasses.replace(world, start=start), 2000, gen)
    info = {
        "config": pc.to_dict(),
        "seconds": round(seconds, 2),
        "clean_full_rate_random_start": ev_random.clean_full_rate,
        "clean_full_rate_mission_start": ev_fixed.clean_full_rate,
        "length_mean_random_start": ev_random.length_mean,
    }
    log(
        f"  pretrained {rows}x{cols}: {recipe.pretrain_episodes} episodes in {seconds:.1f} s; full coverage "
        f"without an illegal move in {ev_random.clean_full_rate:.1%} (random starts), "
        f"{ev_fixed.clean_full_rate:.1%} (start {start})"
    )
    return result.net, info


def evaluate_all(cfg: MissionConfig, policies: dict[str, str], episodes: int, seed: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, spec in policies.items():
        pol_name, data = policy_spec(spec, cfg)
        rep = evaluate(cfg, pol_name, data, episodes, seed).to_dict()
        rep.pop("coverage_heatmaps")
        out[name] = rep
        log(
            f"    {name:10s} return {rep['return_mean']:6.2f} ± {rep['return_ci95']:.2f}  length "
            f"{rep['length_mean']:5.2f}  coverage {rep['coverage_mean']:.3f} "
            f"(full {rep['full_coverage_rate']:.0%})  new features {rep['new_features_mean']:6.0f} "
            f"± {rep['new_features_ci95']:.0f}  illegal {rep['illegal_moves']:.2f}"
        )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--presets", nargs="+", default=["paper-boxes", "patchy", "tiny"], choices=sorted(RECIPES)
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--eval-episodes", type=int, default=30)
    ap.add_argument("--sim-updates", type=int, default=None, help="override the recipe's simulator updates")
    ap.add_argument("--out-dir", type=Path, default=Path("runs/default_policy"))
    ap.add_argument("--no-install", action="store_true", help="do not write into dmarl/data/")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {}
    for name in args.presets:
        recipe = RECIPES[name]
        cfg = preset(name)
        rows, cols = cfg.grid.rows, cfg.grid.cols
        log(f"{name} ({rows}x{cols}, {len(cfg.drones)} drones, max_steps {cfg.episode.max_steps})")
        net, pre_info = pretrained(cfg, recipe, args.seed)
        pre_path = ck.save(
            args.out_dir / f"pretrained_{name}.safetensors", net, (rows, cols), pre_info["config"]
        )
        updates = recipe.sim_updates if args.sim_updates is None else args.sim_updates
        entry: dict[str, Any] = {"pretrain": pre_info}
        train_config: dict[str, Any] = {
            "preset": name,
            "pretrain": pre_info["config"],
            "tool": "make_default_policy",
        }
        curves: dict[str, Any] = {}
        if updates > 0:
            rl = ReinforceConfig(lr=recipe.sim_lr, gamma=0.95, batch_episodes=16, baseline="mean")
            tc = SimTrainConfig(updates=updates, reinforce=rl, seed=args.seed)
            train_config["simulator"] = tc.to_dict()
            t0 = time.perf_counter()
            res = train_in_sim(cfg, tc, net, train_config=train_config)
            net = res.net
            curves = res.curves.to_dict()
            log(f"  trained {updates} updates in the simulator in {time.perf_counter() - t0:.1f} s")
        files = save_run(
            args.out_dir / recipe.file,
            net,
            (rows, cols),
            train_config,
            curves or {"return_mean": [], "length_mean": []},
            f"{name}: simulator training after pretraining",
        )
        log(f"  evaluating on {args.eval_episodes} seeded episodes (seed 1000)")
        policies = {
            "trained": str(files.checkpoint),
            "pretrained": str(pre_path),
            "sweep": "sweep",
            "greedy": "greedy",
            "random": "random",
        }
        entry["evaluation"] = evaluate_all(cfg, policies, args.eval_episodes, 1000)
        data = files.checkpoint.read_bytes()
        entry["sha256"] = ck.from_bytes(data).sha256
        entry["bytes"] = len(data)
        if not args.no_install:
            DATA.mkdir(exist_ok=True)
            (DATA / files.checkpoint.name).write_bytes(data)
            entry["installed"] = str(DATA / files.checkpoint.name)
            log(f"  installed {DATA / files.checkpoint.name} ({len(data)} bytes)")
        report[name] = entry
        assert isinstance(load_policy("default", cfg), NetworkPolicy) or args.no_install
    path = args.out_dir / "report.json"
    path.write_text(json.dumps(report, indent=1) + "\n")
    log(f"report: {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
