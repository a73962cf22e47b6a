"""``dmarl fly`` (record a mission), ``dmarl inspect`` and ``dmarl recover``."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path
from typing import Annotated, Any

import typer

from dmarl.errors import ConfigError


def load_config(
    preset_name: str | None, config: Path | None, seed: int | None, episodes_max_steps: int | None = None
) -> Any:
    """The mission config from --preset / --config / --seed (shared by every command)."""
    from dmarl import config as cfgmod

    if config is not None and preset_name is not None:
        raise ConfigError("give --preset or --config, not both (a TOML file names its preset itself)")
    cfg = cfgmod.load_toml(config) if config is not None else cfgmod.preset(preset_name or "paper-boxes")
    if seed is not None:
        cfg = cfg.replace(seed=seed)
    return cfg


def default_recording_path(preset_name: str, directory: Path = Path("recordings")) -> Path:
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    path = directory / f"{stamp}_{preset_name}.mcap"
    n = 1
    while path.exists():
        path = directory / f"{stamp}_{preset_name}_{n}.mcap"
        n += 1
    return path


def _human_size(n: int) -> str:
    size = float(n)
    for unit in ("B", "KB", "MB", "GB"):
        if size < 1024 or unit == "GB":
            return f"{size:.0f} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1024
    return f"{n} B"  # pragma: no cover


def fly(
    preset: Annotated[
        str | None, typer.Option(help="Mission preset: paper-boxes (default), patchy, house, tiny.")
    ] = None,
    config: Annotated[Path | None, typer.Option(help="Mission TOML file (instead of --preset).")] = None,
    out: Annotated[
        Path | None, typer.Option(help="Recording to write (default recordings/<utc>_<preset>.mcap).")
    ] = None,
    seed: Annotated[int | None, typer.Option(help="Seed (overrides the config's).")] = None,
    policy: Annotated[
        str,
        typer.Option(
            help="default (shipped trained policy), random, sweep, greedy, untrained, or a checkpoint file."
        ),
    ] = "default",
    episodes: Annotated[
        int, typer.Option(min=1, help="Episodes to fly (each a fresh scan of the object).")
    ] = 1,
    link: Annotated[
        str,
        typer.Option(
            "--link",
            help="sim (the config's links: simulator, or bebop drones) or replay:FILE.mcap "
            "(every drone flies inside a recording; --preset/--config then set only the task).",
        ),
    ] = "sim",
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Fly a mission (simulated by default) and record every step to an MCAP file."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from dmarl.commands.common import parse_world
    from dmarl.config import REAL_LINKS
    from dmarl.learning.policies import SweepPolicy, load_policy
    from dmarl.log.mcap_io import RecordingWriter
    from dmarl.mission import Mission, recording_metadata, summary_dict

    world = parse_world(link)
    env = None
    extra_meta: dict[str, str] = {}
    if world.kind == "replay":
        from dmarl.learning.rollouts import environment, replay_metadata, world_config

        task = load_config(preset, config, seed) if preset or config else None
        cfg = world_config(world, task, seed)
        env = environment(world, cfg)
        extra_meta = replay_metadata(world)
    else:
        cfg = load_config(preset, config, seed)
    real = [d.name for d in cfg.drones if d.link in REAL_LINKS]
    if real and episodes > 1:
        raise ConfigError(
            f"real drones ({', '.join(real)}) fly one episode per mission: run dmarl fly again "
            "after putting each drone back below its start cell"
        )
    pol = load_policy(policy, cfg, seed=cfg.seed)
    console = Console(stderr=True)
    if policy == "default" and isinstance(pol, SweepPolicy):
        console.print(f"no trained policy ships for a {cfg.grid.rows}x{cfg.grid.cols} grid: flying 'sweep'")
    path = out if out is not None else default_recording_path(cfg.preset)
    if path.exists():
        raise ConfigError(f"{path} already exists: choose another --out (recordings are never overwritten)")
    if env is None:  # links and view store first: a refused setting leaves no empty recording
        from dmarl.env import MissionEnv

        env = MissionEnv(cfg)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {**recording_metadata(cfg, pol), **extra_meta}
    attachments = (
        [] if pol.checkpoint is None else [("policy.safetensors", "application/octet-stream", pol.checkpoint)]
    )
    total = episodes * cfg.episode.max_steps
    with (
        RecordingWriter(path, meta, attachments) as writer,
        Progress(
            TextColumn("flying"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            console=console,
            transient=True,
            disable=as_json,
        ) as progress,
    ):
        task = progress.add_task("fly", total=total)
        mission = Mission(cfg, pol, sink=writer, env=env)
        try:
            result = mission.run(episodes, on_step=lambda: progress.advance(task))
        except KeyboardInterrupt:
            console.print(f"interrupted: the recording so far is kept in {path}")
            raise
        finally:
            mission.env.close()
    summary = summary_dict(cfg, result)
    summary["policy"] = pol.name
    summary["recording"] = str(path)
    summary["size_bytes"] = path.stat().st_size
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
        return
    out_console = Console()
    cov = ", ".join(f"{face} {100 * c:.0f}%" for face, c in summary["coverage"].items())
    out_console.print(
        f"[bold]dmarl fly[/] {cfg.preset}: {len(cfg.drones)} drones ({', '.join(cfg.agents)}), "
        f"policy {pol.name}\n"
        f"  episodes {summary['episodes']}, steps {summary['steps']}, pictures {summary['pictures']}, "
        f"new features {summary['new_features']}\n"
        f"  coverage per face (last episode): {cov}\n"
        f"  recording {path} ({_human_size(summary['size_bytes'])}), {result.wall_s:.1f} s"
    )


def inspect(
    recording: Annotated[Path, typer.Argument(help="An .mcap recording.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print as JSON.")] = False,
) -> None:
    """Summarise a recording: mission, drones, episodes, steps, pictures, channels, size."""
    from rich.console import Console
    from rich.table import Table

    from dmarl.log.mcap_io import open_recording, summarize

    rec = open_recording(recording)
    info = summarize(rec)
    if as_json:
        typer.echo(json.dumps(info, indent=2, sort_keys=True))
        return
    console = Console()
    state = "complete" if info["complete"] else "crashed (no summary): run `dmarl recover` to repair it"
    console.print(
        f"[bold]{recording}[/] ({_human_size(int(info['size_bytes']))}, {state})\n"
        f"  preset {info['preset']}, drones {', '.join(info['drones'])}, episodes {info['episodes']}, "
        f"steps {info['steps']}, pictures {info['pictures']}, duration {info['duration_s']:.1f} s (log time)"
    )
    table = Table("channel", "messages")
    for topic, n in sorted(info["channels"].items()):
        table.add_row(topic, str(n))
    console.print(table)


def recover(
    recording: Annotated[Path, typer.Argument(help="A crashed (or any) recording.")],
    out: Annotated[Path, typer.Option(help="Where to write the repaired recording.")],
) -> None:
    """Write a valid, complete recording from what a crashed one holds."""
    from dmarl.log.mcap_io import recover as do_recover

    if out.exists():
        raise ConfigError(f"{out} already exists: choose another --out")
    if out.resolve() == recording.resolve():
        raise ConfigError("--out must differ from the input: the original is never modified")
    report = do_recover(recording, out)
    typer.echo(f"recovered {report.steps} steps and {report.captures} pictures into {out}")


def register(app: typer.Typer) -> None:
    app.command()(fly)
    app.command()(inspect)
    app.command()(recover)
