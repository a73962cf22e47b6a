"""``dmarl train`` (in the simulator) and ``dmarl train-from-log`` (from recordings).

Thin commands: build the configs, call one function of dmarl.learning, print a short
rich summary. torch and the simulator are imported inside the commands.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, cast

import typer

from dmarl.commands.common import (
    BaselineOpt,
    Clip,
    ConfigOpt,
    Entropy,
    Gamma,
    Lr,
    Preset,
    Record,
    Seed,
    Threads,
    initial_network,
    mission_config,
    parse_hidden,
    print_table,
    progress_bar,
    sink_factory,
    sound_recording,
)

if TYPE_CHECKING:
    from dmarl.learning.reinforce import Baseline, Estimator


def train_cmd(
    preset: Preset = None,
    config: ConfigOpt = None,
    init: Annotated[
        str | None,
        typer.Option(
            "--init", help="Start from this checkpoint ('default' = the shipped one; none = from scratch)."
        ),
    ] = None,
    updates: Annotated[int, typer.Option("--updates", help="REINFORCE updates.")] = 40,
    batch_episodes: Annotated[
        int, typer.Option("--batch-episodes", help="Drone episodes per update (mission episodes x drones).")
    ] = 16,
    lr: Lr = 1e-2,
    gamma: Gamma = 0.95,
    baseline: BaselineOpt = "mean",
    entropy_coef: Entropy = 0.0,
    grad_clip: Clip = 1.0,
    hidden: Annotated[str, typer.Option("--hidden", help="Hidden widths of a network from scratch.")] = "64",
    seed: Seed = 0,
    record: Record = None,
    out: Annotated[
        Path | None, typer.Option("--out", help="Checkpoint (default runs/train_PRESET.safetensors).")
    ] = None,
    threads: Threads = 1,
) -> None:
    """Train the policy in the simulator with pictures and the novelty reward."""
    import time

    import torch

    from dmarl.learning.artifacts import save_run
    from dmarl.learning.reinforce import ReinforceConfig
    from dmarl.learning.simtrain import SimTrainConfig, train_in_sim

    torch.set_num_threads(max(1, threads))
    cfg = mission_config(preset, config, None)
    rows, cols = cfg.grid.rows, cfg.grid.cols
    rl = ReinforceConfig(
        lr=lr,
        gamma=gamma,
        batch_episodes=batch_episodes,
        baseline=cast("Baseline", baseline),
        entropy_coef=entropy_coef,
        grad_clip=grad_clip,
    )
    tc = SimTrainConfig(updates=updates, reinforce=rl, hidden=parse_hidden(hidden), seed=seed).validate()
    net, source = initial_network(init, rows, cols, tc.hidden, seed)
    train_config: dict[str, Any] = {**tc.to_dict(), "preset": cfg.preset, "init": source}
    out = out or Path("runs") / f"train_{cfg.preset}.safetensors"
    t0 = time.perf_counter()
    with progress_bar(f"training on {cfg.preset}", updates) as advance:
        result = train_in_sim(
            cfg,
            tc,
            net,
            sink_factory=sink_factory(record, "train"),
            progress=advance,
            train_config=train_config,
        )
    seconds = time.perf_counter() - t0
    c = result.curves
    files = save_run(
        out, result.net, (rows, cols), train_config, c.to_dict(), f"training on {cfg.preset} from {source}"
    )
    print_table(
        f"trained on {cfg.preset}",
        [
            ("start", source),
            ("updates / drone episodes", f"{updates} / {c.episodes[-1]} in {seconds:.1f} s"),
            ("return (first -> last update)", f"{c.return_mean[0]:.2f} -> {c.return_mean[-1]:.2f}"),
            ("episode length", f"{c.length_mean[0]:.1f} -> {c.length_mean[-1]:.1f}"),
            ("coverage", f"{c.coverage_mean[0]:.3f} -> {c.coverage_mean[-1]:.3f}"),
            ("checkpoint", str(files.checkpoint)),
            ("learning curves", str(files.plot)),
            *([("recordings", str(record))] if record is not None else []),
        ],
    )


def train_from_log_cmd(
    recordings: Annotated[list[Path], typer.Argument(help="Recordings (.mcap) or folders of them.")],
    init: Annotated[
        str | None,
        typer.Option("--init", help="Start from this checkpoint ('default' = shipped; none = scratch)."),
    ] = None,
    out: Annotated[
        Path | None, typer.Option("--out", help="Checkpoint (default runs/offline_RxC.safetensors).")
    ] = None,
    updates: Annotated[int, typer.Option("--updates", help="REINFORCE updates.")] = 50,
    fresh_rollouts: Annotated[
        int,
        typer.Option("--fresh-rollouts", help="Simulated mission episodes per update (0 = purely offline)."),
    ] = 0,
    logged_per_update: Annotated[
        int, typer.Option("--logged-per-update", help="Logged drone episodes per update (0 = all).")
    ] = 0,
    recompute_rewards: Annotated[
        bool,
        typer.Option(
            "--recompute-rewards",
            help="Recompute rewards from the logged descriptors (current reward config).",
        ),
    ] = False,
    preset: Preset = None,
    config: ConfigOpt = None,
    lr: Lr = 1e-3,
    gamma: Gamma = 0.95,
    baseline: BaselineOpt = "mean",
    entropy_coef: Entropy = 0.0,
    grad_clip: Clip = 1.0,
    is_clip: Annotated[
        float, typer.Option("--is-clip", help="Truncate importance weights at this value.")
    ] = 1.0,
    estimator: Annotated[
        str, typer.Option("--estimator", help="per-decision or per-step importance weights.")
    ] = ("per-decision"),
    hidden: Annotated[str, typer.Option("--hidden", help="Hidden widths of a network from scratch.")] = "64",
    seed: Seed = 0,
    record: Record = None,
    threads: Threads = 1,
) -> None:
    """Learn from recorded flights (simulated or real) and fresh simulated rollouts.

    Rewards (--recompute-rewards) and fresh rollouts follow --preset/--config, else the first recording.
    """
    import time

    import torch

    from dmarl.config import to_dict
    from dmarl.learning.artifacts import save_run
    from dmarl.learning.offline import (
        OfflineConfig,
        check_compatible,
        expand_paths,
        read_logged_episodes,
        train_from_log,
    )
    from dmarl.learning.reinforce import ReinforceConfig
    from dmarl.replay.replayer import recording_config

    torch.set_num_threads(max(1, threads))
    files = expand_paths(recordings)
    checked = [sound_recording(f) for f in files]  # refuses, in one line, any that is not sound
    first_cfg = recording_config(checked[0])
    if preset is not None or config is not None:
        cfg = mission_config(preset, config, seed)
        check_compatible(first_cfg, str(files[0]), cfg.grid.rows, cfg.grid.cols, cfg.reward.max_visit)
    else:
        cfg = first_cfg.replace(seed=seed)
    rows, cols = cfg.grid.rows, cfg.grid.cols
    rl = ReinforceConfig(
        lr=lr,
        gamma=gamma,
        baseline=cast("Baseline", baseline),
        entropy_coef=entropy_coef,
        grad_clip=grad_clip,
        is_clip=is_clip,
        estimator=cast("Estimator", estimator),
    )
    oc = OfflineConfig(
        updates=updates,
        logged_per_update=logged_per_update,
        fresh_rollouts=fresh_rollouts,
        reinforce=rl,
        seed=seed,
    ).validate()
    net, source = initial_network(init, rows, cols, parse_hidden(hidden), seed)
    with progress_bar("reading recordings", len(files)) as advance:
        data = read_logged_episodes(
            files,
            rows,
            cols,
            cfg.reward.max_visit,
            cfg.reward if recompute_rewards else None,
            on_recording=advance,
        )
    train_config: dict[str, Any] = {
        **oc.to_dict(),
        "init": source,
        "recordings": data.recordings,
        "recompute_rewards": recompute_rewards,
        "reward": to_dict(cfg.reward),
    }
    out = out or Path("runs") / f"offline_{rows}x{cols}.safetensors"
    t0 = time.perf_counter()
    with progress_bar("learning from the recordings", updates) as advance:
        result = train_from_log(
            data.episodes,
            net,
            oc,
            rows,
            cols,
            mission_cfg=cfg,
            sink_factory=sink_factory(record, "fresh"),
            progress=advance,
            train_config=train_config,
        )
    seconds = time.perf_counter() - t0
    c = result.curves
    changed = sum(int((e.rewards != e.logged_rewards).any()) for e in data.episodes)
    files_out = save_run(
        out, result.net, (rows, cols), train_config, c.to_dict(), f"learning from {len(files)} recording(s)"
    )
    print_table(
        "trained from recordings",
        [
            ("recordings", f"{len(data.recordings)}"),
            (
                "logged drone episodes",
                f"{len(data.episodes)} ({data.steps} steps; {data.dropped_incomplete} unfinished left out)",
            ),
            ("rewards", f"recomputed, {changed} episode(s) changed" if recompute_rewards else "as logged"),
            ("start", source),
            ("updates", f"{updates} in {seconds:.1f} s, {fresh_rollouts} fresh mission episode(s) each"),
            ("mean importance weight (first -> last)", f"{c.weight_mean[0]:.3f} -> {c.weight_mean[-1]:.3f}"),
            ("weighted return (first -> last)", f"{c.return_mean[0]:.2f} -> {c.return_mean[-1]:.2f}"),
            ("checkpoint", str(files_out.checkpoint)),
            ("learning curves", str(files_out.plot)),
        ],
    )


def register(app: typer.Typer) -> None:
    """Add this module's commands to the app."""
    app.command("train")(train_cmd)
    app.command("train-from-log")(train_from_log_cmd)
