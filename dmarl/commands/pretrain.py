"""``dmarl pretrain``: the paper's first stage, the rules of the grid in a plain grid world.

A thin command: build the config, call ``dmarl.learning.pretrain``, print a summary.
torch is imported inside the command so ``dmarl --help`` stays fast.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, cast

import typer

from dmarl.commands.common import (
    BaselineOpt,
    Clip,
    Entropy,
    Episodes,
    Gamma,
    Lr,
    Seed,
    Threads,
    available_memory_bytes,
    checkpoint_output,
    default_max_steps,
    human_size,
    initial_network,
    output_file,
    parse_cell,
    parse_grid,
    parse_hidden,
    print_table,
    progress_bar,
)
from dmarl.words import counted

if TYPE_CHECKING:
    from dmarl.config import IllegalRule
    from dmarl.learning.reinforce import Baseline


def pretrain_cmd(
    episodes: Episodes = 10_000,
    grid_size: Annotated[str, typer.Option("--grid", help="Grid size ROWSxCOLS.")] = "3x3",
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            parser=output_file,
            metavar="<path>",
            help="Checkpoint path (default runs/pretrain_RxC.safetensors).",
        ),
    ] = None,
    seed: Seed = 0,
    batch_episodes: Annotated[
        int, typer.Option("--batch-episodes", min=1, help="Episodes per update.")
    ] = 100,
    lr: Lr = 1e-2,
    gamma: Gamma = 0.95,
    baseline: BaselineOpt = "mean",
    entropy_coef: Entropy = 0.0,
    grad_clip: Clip = 1.0,
    max_steps: Annotated[
        int | None,
        typer.Option("--max-steps", min=1, help="Moves per episode (default: the preset's for this grid)."),
    ] = None,
    start: Annotated[str, typer.Option("--start", help="Start cell ROW,COL or 'random'.")] = "random",
    revisit_reward: Annotated[float, typer.Option("--revisit-reward", help="Reward of a revisit.")] = -0.1,
    max_visit: Annotated[int, typer.Option("--max-visit", min=1, help="Visits before a cell gives -1.")] = 10,
    illegal_rule: Annotated[str, typer.Option("--illegal-rule", help="stay or terminate.")] = "stay",
    hidden: Annotated[
        str | None,
        typer.Option("--hidden", help="Hidden layer widths of a new network, e.g. 64 or 64,64 (default 64)."),
    ] = None,
    init: Annotated[
        str | None,
        typer.Option(
            "--init",
            help="Continue from this checkpoint ('default' = the one shipped for the grid; "
            "none = a new network, the default).",
        ),
    ] = None,
    eval_episodes: Annotated[
        int, typer.Option("--eval-episodes", min=1, help="Sampled episodes to check after.")
    ] = 2000,
    threads: Threads = 1,
) -> None:
    """Teach a fresh policy the rules of the grid (the paper's first stage), in seconds."""
    rows, cols = parse_grid(grid_size)  # bad input is refused before torch loads
    start_cell, hidden_sizes = parse_cell(start), parse_hidden("64" if hidden is None else hidden)
    import dataclasses
    import time

    import torch

    from dmarl.errors import ConfigError
    from dmarl.learning.artifacts import save_run
    from dmarl.learning.gridworld import GridWorldConfig
    from dmarl.learning.pretrain import (
        PretrainConfig,
        evaluate_gridworld,
        evaluation_bytes,
        pretrain,
        update_bytes,
    )
    from dmarl.learning.reinforce import ReinforceConfig

    torch.set_num_threads(max(1, threads))
    world = GridWorldConfig(
        rows=rows,
        cols=cols,
        max_steps=max_steps if max_steps is not None else default_max_steps(rows, cols),
        max_visit=max_visit,
        start=start_cell,
        illegal_rule=cast("IllegalRule", illegal_rule),  # validated by GridWorldConfig.validate
        revisit=revisit_reward,
    )
    rl = ReinforceConfig(
        lr=lr,
        gamma=gamma,
        batch_episodes=batch_episodes,
        baseline=cast("Baseline", baseline),  # validated by ReinforceConfig.validate
        entropy_coef=entropy_coef,
        grad_clip=grad_clip,
    )
    cfg = PretrainConfig(episodes=episodes, world=world, reinforce=rl, hidden=hidden_sizes, seed=seed)
    cfg.validate()
    net, source = None, None
    if init is not None and init not in ("none", "scratch"):
        net, source = initial_network(init, rows, cols, hidden_sizes, seed, max_visit=world.max_visit)
        if hidden is not None and net.hidden != hidden_sizes:
            raise ConfigError(
                f"--hidden {hidden} differs from the widths of the --init checkpoint "
                f"({','.join(map(str, net.hidden))}): a network keeps its widths; drop one of the two"
            )
        net.train()
        cfg = dataclasses.replace(cfg, hidden=net.hidden)  # what the run's config records
    need, free = update_bytes(cfg), available_memory_bytes()
    if free is not None and need > 0.8 * free:  # refused before it fills the memory, not after
        raise ConfigError(
            f"pretraining a {rows}x{cols} grid holds about {human_size(need)} per update "
            f"({min(batch_episodes, episodes)} episodes x {world.max_steps} moves x {world.obs_dim} "
            f"observation values), more than the {human_size(free)} free here can take: use a "
            "smaller --grid, fewer --batch-episodes or a lower --max-steps"
        )
    need = evaluation_bytes(world, cfg.hidden, eval_episodes)
    if free is not None and need > 0.8 * free:  # the check after the pretraining, refused before it
        raise ConfigError(
            f"checking {counted(eval_episodes, 'episode')} of a {rows}x{cols} grid at once holds about "
            f"{human_size(need)}, more than the {human_size(free)} free here can take: use fewer "
            "--eval-episodes"
        )
    out = out or Path("runs") / f"pretrain_{rows}x{cols}.safetensors"
    checkpoint_output(out)  # before the training
    with progress_bar(f"pretraining {rows}x{cols}", episodes) as advance:
        t0 = time.perf_counter()  # the pretraining's time, not the bar's set-up (0.1 s on a terminal)
        result = pretrain(cfg, net, progress=advance)
        seconds = time.perf_counter() - t0
    ev = evaluate_gridworld(result.net, world, eval_episodes, torch.Generator().manual_seed(seed + 1))
    train_config: dict[str, Any] = cfg.to_dict()
    train_config["evaluation"] = {
        "episodes": ev.episodes,
        "clean_full_rate": ev.clean_full_rate,
        "coverage_mean": ev.coverage_mean,
        "illegal_per_episode": ev.illegal_per_episode,
        "length_mean": ev.length_mean,
    }
    if source is not None:
        train_config["init"] = source
    files = save_run(
        out, result.net, (rows, cols), train_config, result.curves.to_dict(), f"pretraining {rows}x{cols}"
    )
    print_table(
        f"pretrained {rows}x{cols}",
        [
            ("episodes / updates", f"{episodes} / {cfg.updates} in {seconds:.2f} s"),
            (
                "full coverage, no illegal move",
                f"{ev.clean_full_rate:.1%} of {counted(ev.episodes, 'sampled episode')}",
            ),
            ("coverage mean", f"{ev.coverage_mean:.3f}"),
            ("illegal moves per episode", f"{ev.illegal_per_episode:.3f}"),
            ("episode length mean", f"{ev.length_mean:.1f} of {world.max_steps}"),
            ("checkpoint", str(files.checkpoint)),
            ("learning curves", str(files.plot)),
        ],
    )


def register(app: typer.Typer) -> None:
    """Add this module's command to the app."""
    app.command("pretrain")(pretrain_cmd)
