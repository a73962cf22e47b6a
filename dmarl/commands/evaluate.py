"""``dmarl evaluate``: seeded simulated episodes of a policy, with 95% intervals and heatmaps."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dmarl.commands.common import (
    ConfigOpt,
    Preset,
    Seed,
    Threads,
    json_dump,
    mission_config,
    print_table,
    progress_bar,
)


def evaluate_cmd(
    policy: Annotated[
        str, typer.Option("--policy", help="A checkpoint file, default, random, sweep or greedy.")
    ] = ("default"),
    preset: Preset = None,
    config: ConfigOpt = None,
    episodes: Annotated[int, typer.Option("--episodes", help="Mission episodes to fly.")] = 20,
    seed: Seed = 0,
    as_json: Annotated[bool, typer.Option("--json", help="Print the report as JSON.")] = False,
    heatmap: Annotated[
        Path | None,
        typer.Option("--heatmap", help="Coverage heatmap PNG (default next to the checkpoint, or runs/)."),
    ] = None,
    threads: Threads = 1,
) -> None:
    """Evaluate a policy on seeded simulated episodes, with 95% intervals and heatmaps.

    Reports return, episode length, coverage, new features per picture and illegal moves.
    """
    import sys

    from dmarl.learning.evaluate import evaluate
    from dmarl.learning.plots import plot_coverage_heatmaps
    from dmarl.learning.policies import load_policy

    cfg = mission_config(preset, config, seed)
    pol = load_policy(policy, cfg, seed=seed)
    if "torch" in sys.modules:  # a checkpoint flies on numpy: torch is loaded only if the policy needs it
        sys.modules["torch"].set_num_threads(max(1, threads))
    with progress_bar(f"evaluating {pol.name}", episodes) as advance:
        report = evaluate(cfg, pol, episodes, seed, on_episode=advance)
    if heatmap is None:
        p = Path(policy)
        if p.suffix == ".safetensors" and p.exists():
            heatmap = p.with_name(f"{p.stem}.coverage_{cfg.preset}.png")
        else:
            heatmap = Path("runs") / f"evaluate_{policy}_{cfg.preset}.coverage.png"
    plot_coverage_heatmaps(report.heatmaps, heatmap, f"{pol.name} on {cfg.preset}: {episodes} episodes")
    data = report.to_dict()
    data["heatmap"] = str(heatmap)
    if as_json:
        typer.echo(json_dump(data))
        return
    r = report
    print_table(
        f"{pol.name} on {cfg.preset}: {episodes} episodes x {len(cfg.drones)} drones, seed {seed}",
        [
            ("return", f"{r.returns.mean:.3f} ± {r.returns.ci95:.3f}"),
            ("episode length", f"{r.length.mean:.2f} ± {r.length.ci95:.2f} (limit {r.max_steps})"),
            (
                "coverage",
                f"{r.coverage.mean:.3f} ± {r.coverage.ci95:.3f} (full in {r.full_coverage_rate:.0%})",
            ),
            ("new features per picture", f"{r.new_per_picture.mean:.1f} ± {r.new_per_picture.ci95:.1f}"),
            (
                "illegal moves per episode",
                f"{r.illegal.mean:.3f} ± {r.illegal.ci95:.3f} ({r.illegal_total} in all)",
            ),
            ("coverage heatmap", str(heatmap)),
        ],
    )


def register(app: typer.Typer) -> None:
    """Add this module's command to the app."""
    app.command("evaluate")(evaluate_cmd)
