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
    EngineOpt,
    Entropy,
    Gamma,
    Lr,
    Preset,
    Record,
    Seed,
    Threads,
    Workers,
    check_batch_fits,
    check_workers_fit,
    checkpoint_output,
    initial_network,
    mission_config,
    output_file,
    parse_hidden,
    print_table,
    progress_bar,
    record_paths,
    sound_recording,
)
from dmarl.errors import DmarlError, RecordingError
from dmarl.words import counted

if TYPE_CHECKING:
    from dmarl.learning.reinforce import Baseline, Credit

Init = Annotated[
    str | None,
    typer.Option(
        "--init", help="Start from this checkpoint ('default' = the shipped one; none = from scratch)."
    ),
]
CreditOpt = Annotated[
    str,
    typer.Option(
        "--credit",
        help="team (every drone's later rewards, joint ratios; unbiased) or drone (its own only).",
    ),
]


def _reinforce(
    lr: float, gamma: float, baseline: str, credit: str, entropy_coef: float, grad_clip: float, **kw: Any
) -> Any:
    from dmarl.learning.reinforce import ReinforceConfig

    return ReinforceConfig(
        lr=lr,
        gamma=gamma,
        baseline=cast("Baseline", baseline),  # validated by ReinforceConfig.validate
        credit=cast("Credit", credit),
        entropy_coef=entropy_coef,
        grad_clip=grad_clip,
        **kw,
    ).validate()


def train_cmd(
    preset: Preset = None,
    config: ConfigOpt = None,
    init: Init = None,
    updates: Annotated[int, typer.Option("--updates", min=1, help="REINFORCE updates.")] = 40,
    batch_episodes: Annotated[
        int,
        typer.Option(
            "--batch-episodes", min=1, help="Drone episodes per update (mission episodes x drones)."
        ),
    ] = 16,
    lr: Lr = 1e-2,
    gamma: Gamma = 0.95,
    baseline: BaselineOpt = "mean",
    credit: CreditOpt = "team",
    entropy_coef: Entropy = 0.0,
    grad_clip: Clip = 1.0,
    hidden: Annotated[str, typer.Option("--hidden", help="Hidden widths of a network from scratch.")] = "64",
    seed: Seed = 0,
    engine: EngineOpt = "process",
    workers: Workers = 1,
    record: Record = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            parser=output_file,
            metavar="<path>",
            help="Checkpoint (default runs/train_PRESET.safetensors).",
        ),
    ] = None,
    threads: Threads = 1,
) -> None:
    """Train the policy in the simulator with pictures and the novelty reward."""
    from dmarl.parallel import check_engine

    eng = check_engine(engine, workers)
    import time

    import torch

    from dmarl.config import to_dict
    from dmarl.learning.artifacts import save_run
    from dmarl.learning.simtrain import SimTrainConfig, train_in_sim

    torch.set_num_threads(max(1, threads))
    cfg = mission_config(preset, config, None)
    rows, cols = cfg.grid.rows, cfg.grid.cols
    rl = _reinforce(lr, gamma, baseline, credit, entropy_coef, grad_clip, batch_episodes=batch_episodes)
    tc = SimTrainConfig(updates=updates, reinforce=rl, hidden=parse_hidden(hidden), seed=seed).validate()
    check_batch_fits(tc.mission_episodes(len(cfg.drones)), "each update", "use fewer --batch-episodes")
    check_workers_fit(eng, workers, tc.mission_episodes(len(cfg.drones)))
    net, source = initial_network(
        init, rows, cols, tc.hidden, seed, cfg.preset, max_visit=cfg.reward.max_visit
    )
    train_config: dict[str, Any] = {
        **tc.to_dict(),
        "preset": cfg.preset,
        "init": source,
        "reward": to_dict(cfg.reward),  # the visit scale the network learns (weights.visit_scale)
    }
    out = out or Path("runs") / f"train_{cfg.preset}.safetensors"
    checkpoint_output(out)  # before the training
    record_to = record_paths(record, "train")
    t0 = time.perf_counter()
    with progress_bar(f"training on {cfg.preset}", updates) as advance:
        result = train_in_sim(
            cfg,
            tc,
            net,
            engine=eng,
            workers=workers,
            record=record_to,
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
            ("new features per mission episode", f"{c.new_features[0]:.0f} -> {c.new_features[-1]:.0f}"),
            ("checkpoint", str(files.checkpoint)),
            ("learning curves", str(files.plot)),
            *([("recordings", str(record))] if record is not None else []),
        ],
    )


def train_from_log_cmd(
    recordings: Annotated[list[Path], typer.Argument(help="Recordings (.mcap) or folders of them.")],
    init: Init = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            parser=output_file,
            metavar="<path>",
            help="Checkpoint (default runs/offline_RxC.safetensors).",
        ),
    ] = None,
    updates: Annotated[int, typer.Option("--updates", min=1, help="REINFORCE updates.")] = 60,
    estimator: Annotated[
        str,
        typer.Option(
            "--estimator",
            help="auto (per recording: replay where it allows, else importance), replay or importance.",
        ),
    ] = "auto",
    replay_rollouts: Annotated[
        int,
        typer.Option(
            "--replay-rollouts", min=0, help="Mission episodes flown inside the recordings per update."
        ),
    ] = 8,
    fresh_rollouts: Annotated[
        int,
        typer.Option("--fresh-rollouts", min=0, help="Simulated mission episodes per update (0 = none)."),
    ] = 0,
    logged_per_update: Annotated[
        int,
        typer.Option(
            "--logged-per-update", min=0, help="Logged mission episodes per update, importance (0 = all)."
        ),
    ] = 0,
    preset: Preset = None,
    config: ConfigOpt = None,
    lr: Lr = 1e-2,
    gamma: Gamma = 0.95,
    baseline: BaselineOpt = "mean",
    credit: CreditOpt = "team",
    entropy_coef: Entropy = 0.0,
    grad_clip: Clip = 1.0,
    is_clip: Annotated[
        float, typer.Option("--is-clip", help="Truncate importance weights at this value (0 = never).")
    ] = 0.0,
    hidden: Annotated[str, typer.Option("--hidden", help="Hidden widths of a network from scratch.")] = "64",
    seed: Seed = 0,
    engine: EngineOpt = "process",
    workers: Workers = 1,
    record: Record = None,
    threads: Threads = 1,
) -> None:
    """Learn from recorded flights (simulated or real), with fresh simulated rollouts mixed in.

    Logged episodes are flown again inside their recordings where they allow it, re-weighted
    where not.

    The task (reward, episode limits, picture budget) follows --preset/--config, else the first
    recording; rewards of logged episodes are recomputed under it.
    """
    from dmarl.errors import ConfigError
    from dmarl.learning.offline import ESTIMATOR_CHOICES
    from dmarl.parallel import check_engine

    eng = check_engine(engine, workers)
    if estimator not in ESTIMATOR_CHOICES:
        raise ConfigError(f"bad --estimator {estimator!r}: expected one of {', '.join(ESTIMATOR_CHOICES)}")
    if out is not None:  # before the recordings are read (a folder of them takes a while), as
        checkpoint_output(out)  # the default one, which their grid names, is checked below
    import time

    import torch

    from dmarl.config import to_dict
    from dmarl.learning.artifacts import save_run
    from dmarl.learning.offline import (
        OfflineConfig,
        check_compatible,
        expand_paths,
        plan,
        read_logged_episodes,
        train_from_log,
    )
    from dmarl.replay.views import read_views

    torch.set_num_threads(max(1, threads))
    files = expand_paths(recordings)
    refused = []
    for f in files:
        try:
            sound_recording(f)  # refuses, in one line, a recording the doctor rejects
        except DmarlError as e:
            refused.append(e)
    if len(refused) == 1:
        raise refused[0]
    if refused:  # one line each (only the first was named, so fixing it met the next)
        for why in refused:
            typer.echo(f"error: {why}", err=True)
        raise RecordingError(
            f"{len(refused)} of {len(files)} recordings are not sound (each named above): "
            "leave them out (each line says whether `dmarl recover` can save it)"
        )
    rl = _reinforce(lr, gamma, baseline, credit, entropy_coef, grad_clip, is_clip=is_clip)
    oc = OfflineConfig(
        updates=updates,
        replay_rollouts=replay_rollouts,
        logged_per_update=logged_per_update,
        fresh_rollouts=fresh_rollouts,
        reinforce=rl,
        seed=seed,
    ).validate()
    plans, replay, logged = [], [], []
    task = None
    with progress_bar("reading recordings", len(files)) as advance:
        for i, path in enumerate(files):
            views = read_views(path)
            if task is None:
                task = (
                    # its drones fly only in the fresh simulated rollouts; the replayed and
                    # logged episodes fly the recordings' own. Its own seed stays: it builds the
                    # scene the fresh rollouts fly, as `dmarl train` keeps the config's (--seed
                    # seeds the network and every episode)
                    mission_config(preset, config, None, flown=fresh_rollouts > 0)
                    if preset is not None or config is not None  # --preset '' is refused
                    else views.cfg
                )
            rows, cols = task.grid.rows, task.grid.cols
            check_compatible(views.cfg, str(path), rows, cols, task.reward.max_visit)
            data = read_logged_episodes([path], rows, cols, task.reward.max_visit, task.reward)
            unseen = sum(len(views.unseen(d.face)) for d in views.cfg.drones)
            p = plan(str(path), views.complete, unseen, data.missions, estimator)
            plans.append((p, data))
            if p.estimator == "replay":
                replay.append(str(path))
            else:
                logged.extend(data.missions)
            advance(i + 1, len(files))
    assert task is not None
    check_batch_fits(
        (oc.replay_rollouts if replay else 0) + oc.fresh_rollouts,
        "each update",
        "use fewer --replay-rollouts or --fresh-rollouts",
    )
    check_workers_fit(eng, workers, (oc.replay_rollouts if replay else 0) + oc.fresh_rollouts)
    rows, cols = task.grid.rows, task.grid.cols
    net, source = initial_network(
        init, rows, cols, parse_hidden(hidden), seed, task.preset, max_visit=task.reward.max_visit
    )
    train_config: dict[str, Any] = {
        **oc.to_dict(),
        "init": source,
        "recordings": [str(f) for f in files],
        "estimators": {p.source: p.estimator for p, _ in plans},
        "reward": to_dict(task.reward),
        "episode": to_dict(task.episode),
    }
    given = out is not None  # checked, and its note said, before the recordings were read
    out = out or Path("runs") / f"offline_{rows}x{cols}.safetensors"
    checkpoint_output(out, note=not given)  # before the training
    record_to = record_paths(record, "offline")
    t0 = time.perf_counter()
    with progress_bar("learning from the recordings", updates) as advance:
        result = train_from_log(
            net,
            oc,
            task,
            replay=replay,
            logged=logged,
            engine=eng,
            workers=workers,
            record=record_to,
            progress=advance,
            train_config=train_config,
        )
    seconds = time.perf_counter() - t0
    c = result.curves
    files_out = save_run(
        out,
        result.net,
        (rows, cols),
        train_config,
        c.to_dict(),
        f"learning from {counted(len(files), 'recording')}",
    )
    rows_out = [(f"{Path(p.source).name}: {p.estimator}", p.reason) for p, _ in plans]
    dropped = sum(d.dropped_incomplete for _, d in plans)
    rows_out += [
        (
            "logged mission episodes",
            f"{sum(len(d.missions) for _, d in plans)} ({dropped} unfinished left out)",
        ),
        ("start", source),
        (
            "updates",
            f"{updates} in {seconds:.1f} s; per update {replay_rollouts if replay else 0} in the recordings, "
            f"{len(logged) if logged_per_update == 0 else logged_per_update} logged, {fresh_rollouts} fresh",
        ),
        ("mean importance weight (first -> last)", f"{c.weight_mean[0]:.3f} -> {c.weight_mean[-1]:.3f}"),
        ("return (first -> last)", f"{c.return_mean[0]:.2f} -> {c.return_mean[-1]:.2f}"),
        ("checkpoint", str(files_out.checkpoint)),
        ("learning curves", str(files_out.plot)),
    ]
    print_table("trained from recordings", rows_out)


def register(app: typer.Typer) -> None:
    """Add this module's commands to the app."""
    app.command("train")(train_cmd)
    app.command("train-from-log")(train_from_log_cmd)
