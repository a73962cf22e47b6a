"""CLI commands of learning: ``pretrain``, ``train``, ``train-from-log``, ``evaluate``.

Thin commands: build the config, call one function of dmarl.learning, print a short rich
summary. torch, matplotlib and the simulator are imported inside the commands so that
``dmarl --help`` stays fast. User errors are DmarlError subclasses (one line, exit 1).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, cast

import typer

from dmarl.errors import ConfigError

if TYPE_CHECKING:
    from dmarl.config import IllegalRule
    from dmarl.learning.reinforce import Baseline, Estimator


def parse_grid(text: str) -> tuple[int, int]:
    """'RxC' -> (R, C)."""
    try:
        r, c = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"bad grid {text!r}: expected ROWSxCOLS, e.g. 3x3") from None
    if r < 1 or c < 1 or r * c < 2:
        raise ConfigError(f"bad grid {text!r}: expected at least 2 cells")
    return r, c


def parse_cell(text: str) -> tuple[int, int] | None:
    """'random' -> None; 'R,C' -> (R, C) (negative counts from the end)."""
    if text == "random":
        return None
    try:
        r, c = (int(x) for x in text.split(","))
    except ValueError:
        raise ConfigError(f"bad start cell {text!r}: expected 'random' or ROW,COL such as -1,0") from None
    return r, c


def parse_hidden(text: str) -> tuple[int, ...]:
    try:
        out = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ConfigError(
            f"bad hidden sizes {text!r}: expected widths separated by commas, e.g. 64 or 64,64"
        ) from None
    if not out or any(h < 1 for h in out):
        raise ConfigError(f"bad hidden sizes {text!r}: expected positive widths")
    return out


def default_max_steps(rows: int, cols: int) -> int:
    """The episode limit of the preset with this grid size, else 2 * cells + 2."""
    from dmarl.config import PRESETS

    for make in PRESETS.values():
        cfg = make()
        if (cfg.grid.rows, cfg.grid.cols) == (rows, cols):
            return cfg.episode.max_steps
    return 2 * rows * cols + 2


@contextmanager
def progress_bar(description: str, total: int) -> Iterator[Callable[[int, int], None]]:
    """A rich progress bar; yields a progress(done, total) callback."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        transient=True,
    ) as bar:
        task = bar.add_task(description, total=total)

        def advance(done: int, total_: int) -> None:
            bar.update(task, completed=done, total=total_)

        yield advance


def _print_table(title: str, rows: list[tuple[str, str]]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title, show_header=False)
    for k, v in rows:
        table.add_row(k, v)
    Console().print(table)


Episodes = Annotated[int, typer.Option("--episodes", help="Episodes in total.")]
Seed = Annotated[int, typer.Option("--seed", help="Seed of initialisation, sampling and start cells.")]
Lr = Annotated[float, typer.Option("--lr", help="Adam learning rate.")]
Gamma = Annotated[float, typer.Option("--gamma", help="Discount factor.")]
BaselineOpt = Annotated[str, typer.Option("--baseline", help="Return baseline: none (paper), mean, whiten.")]
Entropy = Annotated[float, typer.Option("--entropy-coef", help="Entropy bonus weight (0 = paper).")]
Clip = Annotated[float, typer.Option("--grad-clip", help="Clip the gradient norm (0 = off).")]
Threads = Annotated[
    int, typer.Option("--threads", help="torch intra-op threads (tiny networks run best on 1).")
]


def pretrain_cmd(
    episodes: Episodes = 10_000,
    grid_size: Annotated[str, typer.Option("--grid", help="Grid size ROWSxCOLS.")] = "3x3",
    out: Annotated[
        Path | None, typer.Option("--out", help="Checkpoint path (default runs/pretrain_RxC.safetensors).")
    ] = None,
    seed: Seed = 0,
    batch_episodes: Annotated[int, typer.Option("--batch-episodes", help="Episodes per update.")] = 100,
    lr: Lr = 1e-2,
    gamma: Gamma = 0.95,
    baseline: BaselineOpt = "mean",
    entropy_coef: Entropy = 0.0,
    grad_clip: Clip = 1.0,
    max_steps: Annotated[
        int | None,
        typer.Option("--max-steps", help="Moves per episode (default: the preset's for this grid)."),
    ] = None,
    start: Annotated[str, typer.Option("--start", help="Start cell ROW,COL or 'random'.")] = "random",
    revisit_reward: Annotated[float, typer.Option("--revisit-reward", help="Reward of a revisit.")] = -0.1,
    max_visit: Annotated[int, typer.Option("--max-visit", help="Visits before a cell gives -1.")] = 10,
    illegal_rule: Annotated[str, typer.Option("--illegal-rule", help="stay or terminate.")] = "stay",
    hidden: Annotated[str, typer.Option("--hidden", help="Hidden layer widths, e.g. 64 or 64,64.")] = "64",
    init: Annotated[Path | None, typer.Option("--init", help="Continue from this checkpoint.")] = None,
    eval_episodes: Annotated[
        int, typer.Option("--eval-episodes", help="Sampled episodes to check after.")
    ] = 2000,
    threads: Threads = 1,
) -> None:
    """Teach a fresh policy the rules of the grid (the paper's first stage), in seconds."""
    rows, cols = parse_grid(grid_size)  # bad input is refused before torch loads
    start_cell, hidden_sizes = parse_cell(start), parse_hidden(hidden)
    import time

    import torch

    from dmarl.learning import checkpoint as ck
    from dmarl.learning.artifacts import save_run
    from dmarl.learning.gridworld import GridWorldConfig
    from dmarl.learning.pretrain import PretrainConfig, evaluate_gridworld, pretrain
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
    net = None
    if init is not None:
        start_ck = ck.load(init)
        ck.check_fits(start_ck, rows, cols, str(init))
        net = start_ck.network
        net.train()
    out = out or Path("runs") / f"pretrain_{rows}x{cols}.safetensors"
    t0 = time.perf_counter()
    with progress_bar(f"pretraining {rows}x{cols}", episodes) as advance:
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
    if init is not None:
        train_config["init"] = str(init)
    files = save_run(
        out, result.net, (rows, cols), train_config, result.curves.to_dict(), f"pretraining {rows}x{cols}"
    )
    _print_table(
        f"pretrained {rows}x{cols}",
        [
            ("episodes / updates", f"{episodes} / {cfg.updates} in {seconds:.2f} s"),
            ("full coverage, no illegal move", f"{ev.clean_full_rate:.1%} of {ev.episodes} sampled episodes"),
            ("coverage mean", f"{ev.coverage_mean:.3f}"),
            ("illegal moves per episode", f"{ev.illegal_per_episode:.3f}"),
            ("episode length mean", f"{ev.length_mean:.1f} of {world.max_steps}"),
            ("checkpoint", str(files.checkpoint)),
            ("learning curves", str(files.plot)),
        ],
    )


def _mission_config(preset_name: str | None, config: Path | None, seed: int | None) -> Any:
    from dmarl.commands.fly import load_config

    return load_config(preset_name, config, seed)


def _initial_network(
    init: str | None, rows: int, cols: int, hidden: tuple[int, ...], seed: int
) -> tuple[Any, str]:
    """The network to start from: a checkpoint, the shipped default, or a fresh one."""
    import torch

    from dmarl.core import grid
    from dmarl.errors import CheckpointError
    from dmarl.learning import checkpoint as ck
    from dmarl.learning.network import PolicyNetwork
    from dmarl.learning.policies import default_checkpoint_path

    if init is None or init == "scratch":
        net = PolicyNetwork(
            grid.observation_size(rows, cols), hidden, generator=torch.Generator().manual_seed(seed)
        )
        return net, "scratch"
    path = default_checkpoint_path(rows, cols) if init == "default" else Path(init)
    if path is None:
        raise CheckpointError(f"no default checkpoint ships for a {rows}x{cols} grid: give a checkpoint file")
    ckpt = ck.load(path)
    ck.check_fits(ckpt, rows, cols, str(path))
    return ckpt.network, str(path)


def _sink_factory(record: Path | None, prefix: str) -> Any:
    """--record DIR: every update's rollouts become one recording in DIR."""
    if record is None:
        return None
    from contextlib import contextmanager

    from dmarl.log.mcap_io import RecordingWriter
    from dmarl.mission import recording_metadata

    record.mkdir(parents=True, exist_ok=True)

    @contextmanager
    def factory(update_index: int, cfg: Any, policy: Any) -> Iterator[Any]:
        path = record / f"{prefix}_{update_index:04d}.mcap"
        meta = recording_metadata(cfg, policy)
        with RecordingWriter(
            path, meta, [("policy.safetensors", "application/octet-stream", policy.checkpoint)]
        ) as w:
            yield w

    return factory


Preset = Annotated[str | None, typer.Option("--preset", help="Mission preset: paper-boxes, house, tiny.")]
ConfigOpt = Annotated[Path | None, typer.Option("--config", help="Mission TOML file (instead of --preset).")]
Record = Annotated[
    Path | None, typer.Option("--record", help="Record every update's rollouts as missions in this folder.")
]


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
    cfg = _mission_config(preset, config, None)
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
    net, source = _initial_network(init, rows, cols, tc.hidden, seed)
    train_config: dict[str, Any] = {**tc.to_dict(), "preset": cfg.preset, "init": source}
    out = out or Path("runs") / f"train_{cfg.preset}.safetensors"
    t0 = time.perf_counter()
    with progress_bar(f"training on {cfg.preset}", updates) as advance:
        result = train_in_sim(
            cfg,
            tc,
            net,
            sink_factory=_sink_factory(record, "train"),
            progress=advance,
            train_config=train_config,
        )
    seconds = time.perf_counter() - t0
    c = result.curves
    files = save_run(
        out, result.net, (rows, cols), train_config, c.to_dict(), f"training on {cfg.preset} from {source}"
    )
    _print_table(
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
    from dmarl.log.mcap_io import open_recording
    from dmarl.replay.replayer import recording_config

    torch.set_num_threads(max(1, threads))
    files = expand_paths(recordings)
    first_cfg = recording_config(open_recording(files[0]))
    if preset is not None or config is not None:
        cfg = _mission_config(preset, config, seed)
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
    net, source = _initial_network(init, rows, cols, parse_hidden(hidden), seed)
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
            sink_factory=_sink_factory(record, "fresh"),
            progress=advance,
            train_config=train_config,
        )
    seconds = time.perf_counter() - t0
    c = result.curves
    changed = sum(int((e.rewards != e.logged_rewards).any()) for e in data.episodes)
    files_out = save_run(
        out, result.net, (rows, cols), train_config, c.to_dict(), f"learning from {len(files)} recording(s)"
    )
    _print_table(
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
    import torch

    from dmarl.learning.evaluate import evaluate
    from dmarl.learning.plots import plot_coverage_heatmaps
    from dmarl.learning.policies import load_policy

    torch.set_num_threads(max(1, threads))
    cfg = _mission_config(preset, config, seed)
    pol = load_policy(policy, cfg, seed=seed)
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
        typer.echo(_json_dump(data))
        return
    r = report
    _print_table(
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
    """Add this group's commands to the app."""
    app.command("pretrain")(pretrain_cmd)
    app.command("train")(train_cmd)
    app.command("train-from-log")(train_from_log_cmd)
    app.command("evaluate")(evaluate_cmd)


def _json_dump(data: Any) -> str:
    return json.dumps(data, indent=1, sort_keys=True, default=float)
