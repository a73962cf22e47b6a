"""``dmarl evaluate``: seeded episodes of a policy (in the simulator or inside a recording), with
95% intervals and coverage heatmaps."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dmarl.commands.common import (
    ConfigOpt,
    EngineOpt,
    LinkOpt,
    Preset,
    Threads,
    Workers,
    check_batch_fits,
    check_workers_fit,
    json_dump,
    mission_config,
    parse_world,
    print_table,
    progress_bar,
    set_torch_threads,
    writable_file,
)
from dmarl.errors import ConfigError
from dmarl.words import counted

ConfigSeed = Annotated[
    int | None,
    typer.Option(
        "--seed",
        min=0,
        max=2**63 - 1,
        help=(
            "Seed of the scene, sampling and start cells "
            "(default: the config's; 0 for a preset or a recording)."
        ),
    ),
]


def evaluate_cmd(
    policy: Annotated[
        str, typer.Option("--policy", help="A checkpoint file, default, random, sweep, greedy or untrained.")
    ] = ("default"),
    preset: Preset = None,
    config: ConfigOpt = None,
    link: LinkOpt = "sim",
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="Mission episodes to fly.")] = 20,
    seed: ConfigSeed = None,
    engine: EngineOpt = "process",
    workers: Workers = 1,
    as_json: Annotated[bool, typer.Option("--json", help="Print the report as JSON.")] = False,
    heatmap: Annotated[
        Path | None,
        typer.Option("--heatmap", help="Coverage heatmap PNG (default next to the checkpoint, or runs/)."),
    ] = None,
    no_heatmap: Annotated[
        bool, typer.Option("--no-heatmap", help="Draw no heatmap (nothing is written; --json reports null).")
    ] = False,
    threads: Threads = 1,
) -> None:
    """Evaluate a policy on seeded episodes, with 95% intervals and coverage heatmaps.

    Reports return, episode length, coverage, new features (per picture and per mission
    episode), pictures and illegal moves. --link replay:FILE flies inside a recording.
    """
    from dmarl.parallel import check_engine

    eng = check_engine(engine, workers)
    check_batch_fits(episodes, "the evaluation", "use fewer --episodes")
    check_workers_fit(eng, workers, episodes)
    world = parse_world(link)
    from dmarl.learning.evaluate import evaluate
    from dmarl.learning.policies import default_checkpoint, policy_spec
    from dmarl.learning.rollouts import world_config

    set_torch_threads(threads)  # only if something imported torch (evaluation flies numpy)
    sim = world.kind == "sim"  # else the recording's drones fly: the config sets the task only
    given = preset is not None or config is not None  # --preset '' is refused, not dropped
    task = mission_config(preset, config, seed, flown=sim) if sim or given else None
    if seed is None:  # the config's seed, as `dmarl fly --config` and `dmarl train --config` fly it
        seed = task.seed if task is not None else 0
    cfg = world_config(world, task, seed)
    name, data = policy_spec(policy, cfg, seed)
    if policy == "default" and data is None:  # on stderr: --json keeps stdout to the JSON
        typer.echo(f"note: {default_checkpoint(cfg)[1]}: evaluating 'sweep'", err=True)
    from dmarl.learning.heatmap import temporary_path, write_heatmaps

    # one name per (policy, world): an evaluation inside a recording never overwrites the
    # simulator's, and the title says where it was flown
    where = cfg.preset if world.kind == "sim" else f"{cfg.preset}_in_{Path(world.source).stem}"
    if no_heatmap and heatmap is not None:
        raise ConfigError("give --heatmap FILE.png or --no-heatmap, not both")
    if heatmap is None and not no_heatmap:
        p = Path(policy)
        if p.suffix == ".safetensors" and p.exists():
            heatmap = p.with_name(f"{p.stem}.coverage_{where}.png")
        else:
            heatmap = Path("runs") / f"evaluate_{policy}.coverage_{where}.png"
    if heatmap is not None:
        # before the episodes are flown, not after
        writable_file(heatmap, "heatmap", ".png", also=[temporary_path(heatmap)])
    with progress_bar(f"evaluating {name}", episodes) as advance:
        report = evaluate(
            cfg, name, data, episodes, seed, world=world, engine=eng, workers=workers, on_episode=advance
        )
    title = f"{name} on {cfg.preset}: {counted(episodes, 'episode')}"
    if world.kind != "sim":
        title += f" in {Path(world.source).name}"
    if heatmap is not None:
        write_heatmaps(report.heatmaps, heatmap, title, report.no_fly_cells)
    out = report.to_dict()
    out["heatmap"] = None if heatmap is None else str(heatmap)
    if as_json:
        typer.echo(json_dump(out))
        return
    r = report
    rows = [
        ("return", f"{r.returns.mean:.3f} ± {r.returns.ci95:.3f}"),
        ("episode length", f"{r.length.mean:.2f} ± {r.length.ci95:.2f} (limit {r.max_steps})"),
        ("coverage", f"{r.coverage.mean:.3f} ± {r.coverage.ci95:.3f} (full in {r.full_coverage_rate:.0%})"),
        ("new features per mission episode", f"{r.new_features.mean:.0f} ± {r.new_features.ci95:.0f}"),
        ("pictures per mission episode", f"{r.pictures.mean:.1f} ± {r.pictures.ci95:.1f}"),
        ("new features per picture", f"{r.new_per_picture.mean:.1f} ± {r.new_per_picture.ci95:.1f}"),
        (
            "illegal moves per episode",
            f"{r.illegal.mean:.3f} ± {r.illegal.ci95:.3f} ({r.illegal_total} in all)",
        ),
    ]
    if world.kind != "sim":
        rows.append(("into cells the recording never saw", counted(r.no_fly_total, "move")))
    rows += [
        ("flown in", r.world),
        ("coverage heatmap", "none (--no-heatmap)" if heatmap is None else str(heatmap)),
    ]
    drones = counted(len(cfg.drones), "drone")
    print_table(f"{name} on {cfg.preset}: {counted(episodes, 'episode')} x {drones}, seed {seed}", rows)


def register(app: typer.Typer) -> None:
    """Add this module's command to the app."""
    app.command("evaluate")(evaluate_cmd)
