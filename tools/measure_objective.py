"""Measure what each objective pays for: the numbers behind ``reward.objective``.

Two questions, on the presets given (default paper-boxes and tiny):

1. **Does delay pay?** The sweep (cover the face in the fewest moves) against a hand
   policy that sweeps until one cell is left, dithers between two visited cells, and enters
   the last cell on the last allowed move. Mean return per drone episode under the paper's
   reward and under the 'features' objective, with the episode length and the distinct new
   features per mission episode (what a user gets). A reward under which the dithering
   policy out-earns the sweep pays for delay.
2. **What does training learn?** From one pretrained network, ``--updates`` simulator
   updates under each objective (same seeds and hyper-parameters), then the learned policy
   is evaluated in the simulator: coverage, episode length, new features per mission episode.

Also printed: the distribution of new features of first visits and revisits (random walks),
which is what bounds a step cost if revisits were paid.

    python tools/measure_objective.py                    # both questions, paper-boxes and tiny
    python tools/measure_objective.py --presets paper-boxes --updates 20 --json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import torch

from dmarl.config import MissionConfig, preset
from dmarl.core import grid
from dmarl.core.policy import ActionChoice
from dmarl.env import MissionEnv
from dmarl.learning.evaluate import evaluate
from dmarl.learning.gridworld import GridWorldConfig
from dmarl.learning.policies import SweepPolicy
from dmarl.learning.pretrain import PretrainConfig, pretrain
from dmarl.learning.reinforce import ReinforceConfig
from dmarl.learning.simtrain import SimTrainConfig, checkpoint_bytes, train_in_sim
from dmarl.mission import Mission


class DitherPolicy:
    """Sweep until one cell is left, then go back and forth next to it, and enter it on the
    last move of the episode (the longest an episode can be delayed and still cover)."""

    name = "dither"
    checkpoint = None

    def __init__(self, rows: int, cols: int, max_steps: int) -> None:
        self.rows, self.cols, self.max_steps = rows, cols, max_steps
        self.sweep = SweepPolicy(rows, cols)
        self.moves: dict[str, int] = {}

    def reset(self, starts: dict[str, grid.Cell]) -> None:
        self.sweep.reset(starts)
        self.moves = dict.fromkeys(starts, 0)

    def act(
        self, agent: str, obs: np.ndarray, legal: tuple[bool, ...], rng: np.random.Generator
    ) -> ActionChoice:
        n = self.rows * self.cols
        cell = grid.decode_cell(obs, self.rows, self.cols)
        left = [divmod(i, self.cols) for i in range(n) if obs[n + i] == 0]
        self.moves[agent] += 1
        step = self.moves[agent]
        choice = self.sweep.act(agent, obs, legal, rng)
        if len(left) != 1:
            return choice
        last = left[0]
        moves = [a for a in range(4) if legal[a]]
        if any(grid.move(cell, a) == last for a in moves):
            # next to it: entering now, or in 2, 4, ... moves (away and back); enter on the last chance
            if step >= self.max_steps - 1:
                return _det(next(a for a in moves if grid.move(cell, a) == last))
            return _det(next(a for a in moves if grid.move(cell, a) != last))
        back = [a for a in moves if _adjacent(grid.move(cell, a), last)]
        return _det(back[0]) if back else choice


def _adjacent(a: grid.Cell, b: grid.Cell) -> bool:
    return abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1


def _det(action: int) -> ActionChoice:
    p = [0.0] * 4
    p[action] = 1.0
    return ActionChoice(action, (p[0], p[1], p[2], p[3]), 0.0)


def with_objective(cfg: MissionConfig, objective: str) -> MissionConfig:
    return cfg.replace(reward=dataclasses.replace(cfg.reward, objective=objective))  # type: ignore[arg-type]


def fly(cfg: MissionConfig, policy: Any, episodes: int) -> dict[str, float]:
    env = MissionEnv(cfg)
    rets, lens, feats, covs = [], [], [], []
    for e in range(episodes):
        res = Mission(cfg.replace(seed=cfg.seed + e), policy, env=env).run(1).episodes[0]
        rets += list(res.returns.values())
        lens += list(res.lengths.values())
        covs += list(res.coverage.values())
        feats.append(res.new_features)
    return {
        "return_mean": float(np.mean(rets)),
        "length_mean": float(np.mean(lens)),
        "coverage_mean": float(np.mean(covs)),
        "new_features_mean": float(np.mean(feats)),
    }


def novelty_distribution(cfg: MissionConfig, episodes: int) -> dict[str, dict[str, float]]:
    env = MissionEnv(cfg)
    rng = np.random.default_rng(0)
    out: dict[str, list[int]] = {"first": [], "revisit": []}
    for e in range(episodes):
        _, infos = env.reset(seed=e)
        while env.agents:
            acts = {
                a: int(rng.choice([i for i in range(4) if infos[a]["legal_mask"][i]])) for a in env.agents
            }
            _, _, _, _, step_infos = env.step(acts)
            for info in step_infos.values():
                p = info["reward_parts"]
                if p.case in out:
                    out[p.case].append(p.n_new)
            infos = {**infos, **step_infos}
    n_ref = cfg.episode.n_features
    return {
        k: {
            "share_median": float(np.median(v)) / n_ref,
            "share_p95": float(np.percentile(v, 95)) / n_ref,
            "share_max": float(np.max(v)) / n_ref,
            "share_min": float(np.min(v)) / n_ref,
            "samples": len(v),
        }
        for k, v in out.items()
    }


def train_under(
    cfg: MissionConfig, objective: str, net: Any, updates: int, episodes: int
) -> dict[str, float]:
    import copy

    task = with_objective(cfg, objective)
    tc = SimTrainConfig(updates=updates, reinforce=ReinforceConfig(lr=1e-2, batch_episodes=16), seed=7)
    res = train_in_sim(task, tc, copy.deepcopy(net))
    data = checkpoint_bytes(res.net, cfg.grid.rows, cfg.grid.cols, {"objective": objective})
    rep = evaluate(task, f"trained under {objective}", data, episodes, seed=1000)  # its return under it
    return {
        "return_mean": rep.returns.mean,
        "coverage_mean": rep.coverage.mean,
        "full_coverage_rate": rep.full_coverage_rate,
        "length_mean": rep.length.mean,
        "new_features_mean": rep.new_features.mean,
        "batch_length_first_last": [res.curves.length_mean[0], res.curves.length_mean[-1]],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["paper-boxes", "tiny"])
    ap.add_argument("--episodes", type=int, default=10, help="mission episodes per measurement")
    ap.add_argument("--updates", type=int, default=20, help="simulator updates per objective (0 = skip)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    report: dict[str, Any] = {}
    for name in args.presets:
        cfg = preset(name)
        rows, cols, steps = cfg.grid.rows, cfg.grid.cols, cfg.episode.max_steps
        entry: dict[str, Any] = {"novelty": novelty_distribution(cfg, args.episodes)}
        for objective in ("paper", "features"):
            task = with_objective(cfg, objective)
            entry[objective] = {
                "sweep": fly(task, SweepPolicy(rows, cols), args.episodes),
                "dither": fly(task, DitherPolicy(rows, cols, steps), args.episodes),
            }
        if args.updates:
            world = GridWorldConfig(rows=rows, cols=cols, max_steps=steps, max_visit=cfg.reward.max_visit)
            pre = pretrain(PretrainConfig(episodes=10_000, world=world, seed=0)).net
            for objective in ("paper", "features"):
                entry[objective]["trained"] = train_under(cfg, objective, pre, args.updates, 50)
        report[name] = entry
        print(f"{name}:", file=sys.stderr, flush=True)
        for objective in ("paper", "features"):
            for pol, r in entry[objective].items():
                print(
                    f"  {objective:8s} {pol:7s} return {r.get('return_mean', float('nan')):6.2f}  length "
                    f"{r['length_mean']:5.2f}  coverage {r['coverage_mean']:.3f}  new features "
                    f"{r['new_features_mean']:7.0f}",
                    file=sys.stderr,
                )
    if args.json:
        print(json.dumps(report, indent=1, sort_keys=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
