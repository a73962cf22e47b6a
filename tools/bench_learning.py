"""Where learning wins: policy x (new features, pictures, completeness of the rebuilt model).

On a preset whose value is uneven (default ``patchy``: plain walls below photo crates, a brick
pillar, a budget of 5 pictures per drone for 9 cells), these policies fly:

- ``learned (default)``: the policy shipped for the preset (grid-world pretraining, then the
  simulator; tools/make_default_policy.py);
- ``learned from a sweep recording``: a network trained from scratch by ``train_from_log``
  inside one recorded survey (a sweep of every cell, flown without the budget) served back
  through the replay link, with the preset's budget as the task, and no simulator at all;
- ``sweep``, ``greedy``, ``random``.

For each: ``new_features`` (distinct novel descriptors per mission episode, mean and 95%
interval over ``--episodes`` episodes, in the simulator) and ``pictures``; and the
completeness at ``--tau`` (2 cm) of ``dmarl reconstruct`` (known poses, the defaults) of
``--rebuilds`` recorded flights per picture budget in ``--budgets``. Completeness is scored
against one reference for every policy: the true surface seen by at least two pictures of a
full survey of the flown faces (every cell), so a policy that looks at less scores less.
``--plot`` draws completeness against pictures per mission episode, one line per policy.

    python tools/bench_learning.py                                # patchy, the table, --json too
    python tools/bench_learning.py --plot docs/learning_completeness.png
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import torch

from dmarl.config import MissionConfig, preset
from dmarl.learning.evaluate import Stat, evaluate
from dmarl.learning.offline import OfflineConfig, train_from_log
from dmarl.learning.policies import policy_spec
from dmarl.learning.reinforce import ReinforceConfig
from dmarl.learning.rollouts import SIM, episode_seed, make_tasks
from dmarl.learning.simtrain import checkpoint_bytes, new_network
from dmarl.recon import truth
from dmarl.recon.ply import read_ply
from dmarl.recon.recording import load_pictures, rebuild_recording
from dmarl.world.scene import build_scene
from dmarl.world.viewpoints import viewpoint_pose


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def with_budget(cfg: MissionConfig, pictures: int) -> MissionConfig:
    return cfg.replace(episode=dataclasses.replace(cfg.episode, max_pictures=pictures))


def survey(cfg: MissionConfig, path: Path) -> Path:
    """A sweep of every cell (no picture budget), recorded."""
    from dmarl.learning.rollouts import fly_task

    (task,) = make_tasks(with_budget(cfg, 0), SIM, "sweep", None, [cfg.seed], lambda i: str(path))
    fly_task(task)
    return path


def learn_from_recording(cfg: MissionConfig, recording: Path, updates: int, seed: int) -> bytes:
    net = new_network(cfg, (64,), seed)
    oc = OfflineConfig(updates=updates, replay_rollouts=8, reinforce=ReinforceConfig(lr=1e-2), seed=seed)
    res = train_from_log(net, oc, cfg, replay=[str(recording)])
    return checkpoint_bytes(res.net, cfg.grid.rows, cfg.grid.cols, {"stage": "offline", "bench": "learning"})


def full_survey_reference(cfg: MissionConfig, tau_m: float) -> tuple[Any, truth.Reference]:
    """The true surface seen by at least two pictures of a survey of every cell of the flown faces."""
    from dmarl.recon.data import Intrinsics

    scene = build_scene(cfg)
    cam = cfg.camera
    poses = [
        viewpoint_pose(cfg, scene, d.face, (r, c))
        for d in cfg.drones
        for r in range(cfg.grid.rows)
        for c in range(cfg.grid.cols)
    ]
    intr = Intrinsics(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    return scene, truth.seen_reference(scene, poses, intr, truth.sample_spacing(tau_m))


def completeness(
    cfg: MissionConfig, name: str, data: bytes | None, budget: int, n: int, tau_m: float, ref: Any, work: Path
) -> dict[str, float]:
    from dmarl.learning.rollouts import fly_task

    scene, reference = ref
    task_cfg = with_budget(cfg, budget)
    seeds = [episode_seed(cfg.seed + 7, budget, i) for i in range(n)]
    values, pictures, seconds = [], [], []
    for i, task in enumerate(make_tasks(task_cfg, SIM, name, data, seeds, lambda i: str(work / f"{i}.mcap"))):
        path = Path(task.record)
        path.unlink(missing_ok=True)
        fly_task(task)
        t0 = time.perf_counter()
        summary = rebuild_recording(path, out_dir=work / f"model_{i}")
        seconds.append(time.perf_counter() - t0)
        xyz, _ = read_ply(Path(summary["ply"]))
        faces = [d.face for d in cfg.drones]
        score = truth.score_against_scene(scene, xyz, reference, tau_m, faces)
        values.append(score.to_dict()["completeness"] or 0.0)
        pictures.append(len(load_pictures(path).images))
    return {
        "completeness": float(np.mean(values)),
        "completeness_values": values,
        "pictures": float(np.mean(pictures)),
        "rebuild_s": float(np.median(seconds)),
    }


def stat(s: Stat) -> list[float]:
    return [round(s.mean, 2), round(s.ci95, 2)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="patchy")
    ap.add_argument("--episodes", type=int, default=50, help="evaluation episodes per policy")
    ap.add_argument("--budgets", type=int, nargs="+", default=[3, 5, 7, 9], help="pictures per drone")
    ap.add_argument("--rebuilds", type=int, default=2, help="recorded flights rebuilt per policy and budget")
    ap.add_argument("--offline-updates", type=int, default=60)
    ap.add_argument("--tau", type=float, default=0.02)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--plot", type=Path, default=None)
    ap.add_argument("--replot", type=Path, default=None, help="only draw --plot from a saved --json output")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    cfg = preset(args.preset)
    if args.replot is not None and args.plot is not None:
        plot(json.loads(args.replot.read_text()), cfg, args.plot)
        return 0
    work = Path(tempfile.mkdtemp(prefix="bench_learning_"))
    t0 = time.perf_counter()
    rec = survey(cfg, work / "survey.mcap")
    offline = learn_from_recording(cfg, rec, args.offline_updates, seed=0)
    took = time.perf_counter() - t0
    log(f"learned from the survey recording ({args.offline_updates} updates) in {took:.0f} s")
    policies: dict[str, tuple[str, bytes | None]] = {
        "learned (default)": policy_spec("default", cfg),
        "learned from a sweep recording": ("learned from a sweep recording", offline),
        "sweep": ("sweep", None),
        "greedy": ("greedy", None),
        "random": ("random", None),
    }
    ref = full_survey_reference(cfg, args.tau)
    rows: dict[str, Any] = {}
    for label, (name, data) in policies.items():
        rep = evaluate(cfg, name, data, args.episodes, args.seed)
        row: dict[str, Any] = {
            "policy": name,
            "new_features": stat(rep.new_features),
            "pictures": stat(rep.pictures),
            "coverage": round(rep.coverage.mean, 3),
            "illegal_moves": round(rep.illegal.mean, 2),
            "budgets": {},
        }
        for b in args.budgets:
            sub = work / f"{label.replace(' ', '_')}_{b}"
            sub.mkdir(parents=True, exist_ok=True)
            row["budgets"][str(b)] = completeness(cfg, name, data, b, args.rebuilds, args.tau, ref, sub)
        rows[label] = row
        at = row["budgets"].get(str(cfg.episode.max_pictures), {})
        nf, ci = row["new_features"]
        log(
            f"{label:32s} new features {nf:7.0f} ± {ci:<4.0f} pictures {row['pictures'][0]:4.1f}  "
            f"completeness@{args.tau * 100:.0f}cm (budget {cfg.episode.max_pictures}) "
            f"{at.get('completeness', float('nan')):.3f}"
        )
    sweep = rows["sweep"]["new_features"][0]
    for row in rows.values():
        row["new_features_vs_sweep"] = round(row["new_features"][0] / sweep, 3)
    result = {"preset": args.preset, "episodes": args.episodes, "tau_m": args.tau, "policies": rows}
    if args.plot is not None:
        plot(result, cfg, args.plot)
        result["plot"] = str(args.plot)
    if args.json:
        print(json.dumps(result, indent=1, sort_keys=True))
    else:
        b = str(cfg.episode.max_pictures)
        head = ("new features / episode", "x sweep", "pictures", "completeness")
        print(f"{'policy':32s} {head[0]:>24s} {head[1]:>8s} {head[2]:>9s} {head[3]:>13s}")
        for label, row in rows.items():
            c = row["budgets"].get(b, {}).get("completeness", float("nan"))
            nf = f"{row['new_features'][0]:.0f} ± {row['new_features'][1]:.0f}"
            ratio, pics = row["new_features_vs_sweep"], row["pictures"][0]
            print(f"{label:32s} {nf:>24s} {ratio:8.2f} {pics:9.1f} {c:13.3f}")
    return 0


def plot(result: dict[str, Any], cfg: MissionConfig, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    styles = [("o", "-"), ("s", "-"), ("^", "-"), ("D", "--"), ("v", ":")]  # identical policies stay visible
    for i, (label, row) in enumerate(result["policies"].items()):
        pts = sorted((v["pictures"], v["completeness"]) for v in row["budgets"].values())
        marker, line = styles[i % len(styles)]
        ax.plot(
            [p for p, _ in pts],
            [c for _, c in pts],
            marker=marker,
            linestyle=line,
            color=f"C{i}",
            label=label,
            markerfacecolor="none" if line != "-" else None,
        )
    budget = cfg.episode.max_pictures * len(cfg.drones)
    ax.axvline(
        budget, color="grey", linestyle="--", linewidth=1, label=f"the preset's budget ({budget} pictures)"
    )
    ax.set_xlabel("pictures per mission episode")
    ax.set_ylabel(f"completeness at {result['tau_m'] * 100:.0f} cm (vs a full survey)")
    ax.set_title(f"{result['preset']}: what each picture budget rebuilds")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
