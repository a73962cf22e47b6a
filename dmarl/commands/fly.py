"""``dmarl fly`` (record a mission), ``dmarl inspect`` and ``dmarl recover``.

Exit codes: 0 done (inspect: the recording is sound); 1 one line on stderr saying what is
wrong and what to do (inspect: the recording has a problem, shown after its summary);
2 a usage error; 130 / 143 a flight stopped by Ctrl-C / SIGTERM, its recording closed.
"""

from __future__ import annotations

import datetime as dt
import errno
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from dmarl.commands.common import (
    RecordingOut,
    config_file,
    human_size,
    json_dump,
    output_file,
    progress_bar,
    show_table,
    styled,
    text_console,
    writable_file,
)
from dmarl.errors import ConfigError, RecordingError
from dmarl.words import counted


def load_config(
    preset_name: str | None,
    config: Path | None,
    seed: int | None,
    episodes_max_steps: int | None = None,
    *,
    flown: bool = True,
) -> Any:
    """The mission config from --preset / --config / --seed (shared by every command).
    ``flown`` False: only its task is used (a recording's world flies it), so its drones'
    no-fly cells are not checked (:func:`check_reachable`)."""
    from dmarl import config as cfgmod

    if config is not None and preset_name is not None:
        raise ConfigError("give --preset or --config, not both (a TOML file names its preset itself)")
    if config is not None:
        raw = cfgmod.read_toml(config)
        if not raw:  # valid TOML, but most likely the wrong or a truncated file: say so, then go on
            typer.echo(f"note: {config} sets nothing; using the defaults of preset paper-boxes", err=True)
        cfg = cfgmod.from_dict(raw)
    else:
        cfg = cfgmod.preset("paper-boxes" if preset_name is None else preset_name)  # '' is refused
    if seed is not None:
        cfg = cfg.replace(seed=seed)
    if flown:
        check_reachable(cfg)
        short = too_few_steps(cfg)
        if short is not None:
            typer.echo(f"note: {short}", err=True)
    return cfg


def too_few_steps(cfg: Any) -> str | None:
    """What to say when ``episode.max_steps`` is fewer moves than a drone needs to visit every
    cell it may (a grid made larger without raising it covered 69 % and said nothing); None
    when it is enough, or when a picture budget (``episode.max_pictures``) bounds the
    episode on purpose."""
    if cfg.episode.max_pictures:
        return None
    for d in cfg.drones:
        cells = cfg.grid.rows * cfg.grid.cols - len(d.no_fly_cells(cfg.grid))
        if cfg.episode.max_steps < cells - 1:
            return (
                f"episode.max_steps {cfg.episode.max_steps} is fewer than the {cells - 1} moves {d.name} "
                f"needs to visit all {cells} cells of its {cfg.grid.rows}x{cfg.grid.cols} grid: coverage "
                f"stays below 100 % (raise episode.max_steps to {cells - 1} or more)"
            )
    return None


def check_reachable(cfg: Any) -> None:
    """ConfigError when a drone's no-fly cells wall off cells it should photograph: no move
    reaches them, so coverage never completes and an episode runs to its step limit. (A
    world served back from a recording may have such cells, which it never photographed; it
    is not built through here, and a config that sets only its task is not checked.)"""
    from dmarl.core import grid

    rows, cols = cfg.grid.rows, cfg.grid.cols
    for d in cfg.drones:
        cut = grid.unreachable(rows, cols, d.start_cell(cfg.grid), d.no_fly_cells(cfg.grid))
        if cut:
            cells = ", ".join(f"[{r}, {c}]" for r, c in cut[:6]) + (", ..." if len(cut) > 6 else "")
            raise ConfigError(
                f"drones[{d.name}].no_fly walls off {counted(len(cut), 'cell')} from its start "
                f"{list(d.start_cell(cfg.grid))}: {cells}; no move reaches them, so they are never "
                "photographed: free a path to them, or list them in no_fly too"
            )


def default_recording_path(preset_name: str, directory: Path = Path("recordings")) -> Path:
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    path = directory / f"{stamp}_{preset_name}.mcap"
    n = 1
    while path.exists():
        path = directory / f"{stamp}_{preset_name}_{n}.mcap"
        n += 1
    return path


def new_recording(out: Path | None, preset_name: str, meta: dict[str, str], attachments: Any) -> Any:
    """The RecordingWriter of a new recording at ``out``, or at the next free default path
    (``recordings/<UTC time>_<preset>.mcap``) when ``out`` is None. A default path that
    another process created in the meantime (two flights started in the same second) moves
    on to the next name; an ``--out`` that exists is refused."""
    from dmarl.errors import RecordingExists
    from dmarl.log.mcap_io import RecordingWriter

    path = out if out is not None else default_recording_path(preset_name)
    for _ in range(1000):
        writable_file(path, "recording", ".mcap")  # its folder made; one that cannot be is one line
        try:
            return RecordingWriter(path, meta, attachments)
        except RecordingExists:
            if out is not None:
                raise
            path = default_recording_path(preset_name)
    raise RecordingExists(f"no free recording name like {path} in 1000 tries: give one with --out")


def resolve_policy(spec: str, cfg: Any) -> Any:
    """``--policy``: a name, or a checkpoint file (one line naming a path that does not exist)."""
    from dmarl.errors import CheckpointError
    from dmarl.learning.policies import POLICY_NAMES, load_policy

    if spec not in POLICY_NAMES and not Path(spec).exists() and (Path(spec).suffix or "/" in spec):
        raise CheckpointError(
            f"policy checkpoint {spec} not found: check the path, or give one of {', '.join(POLICY_NAMES)}"
        )
    return load_policy(spec, cfg, seed=cfg.seed)


def fly(
    preset: Annotated[
        str | None,
        typer.Option(
            help="Mission preset: paper-boxes (the default), patchy, house, tiny, paper-boxes-real."
        ),
    ] = None,
    config: Annotated[
        Path | None, typer.Option(parser=config_file, help="Mission TOML file (instead of --preset).")
    ] = None,
    out: RecordingOut = None,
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
            help="sim (the config's links: simulator, bebop or airsim drones) or replay:FILE.mcap "
            "(every drone flies inside a recording; --preset/--config then set only the task).",
        ),
    ] = "sim",
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Fly a mission (simulated by default) and record every step to an MCAP file.

    Ctrl-C or SIGTERM: every drone lands and the recording is closed, then exit 130 or 143.
    """
    from dmarl.commands.common import parse_world
    from dmarl.config import REAL_LINKS, WALL_CLOCK_LINKS
    from dmarl.env import MissionEnv
    from dmarl.errors import DmarlError
    from dmarl.learning.policies import SweepPolicy, default_checkpoint
    from dmarl.log.writer import RecordingWriteError
    from dmarl.mission import Mission, recording_metadata, summary_dict
    from dmarl.stopping import EXIT_INTERRUPTED, EXIT_TERMINATED, Terminated, stop_reason

    world = parse_world(link)
    env: MissionEnv | None = None
    extra_meta: dict[str, str] = {}
    if world.kind == "replay":
        from dmarl.learning.rollouts import environment, replay_metadata, world_config

        given = preset is not None or config is not None  # --preset '' is refused, not dropped
        task = load_config(preset, config, seed, flown=False) if given else None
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
    pol = resolve_policy(policy, cfg)
    console = text_console(stderr=True, soft_wrap=True)  # a note is one line, also in a log
    if policy == "default" and isinstance(pol, SweepPolicy):
        console.print(f"{default_checkpoint(cfg)[1]}: flying 'sweep'")
    path = out if out is not None else default_recording_path(cfg.preset)
    if path.exists():
        raise ConfigError(f"{path} already exists: choose another --out (recordings are never overwritten)")
    writable_file(path, "recording", ".mcap", make_folder=False)  # before the scene is built
    if env is None:  # links and view store first: a refused setting leaves no empty recording
        from dmarl.env import MissionEnv

        env = MissionEnv(cfg)
    meta = {**recording_metadata(cfg, pol), **extra_meta}
    attachments = (
        [] if pol.checkpoint is None else [("policy.safetensors", "application/octet-stream", pol.checkpoint)]
    )
    stopped: KeyboardInterrupt | None = None
    flight_failed = False
    mission: Mission | None = None
    try:
        with new_recording(out, cfg.preset, meta, attachments) as writer:
            path = writer.path
            wall = any(d.link in WALL_CLOCK_LINKS for d in cfg.drones)
            mission = Mission(cfg, pol, sink=writer, env=env, clock=time.time_ns if wall else None)
            with progress_bar("flying", episodes * cfg.episode.max_steps, quiet=as_json) as advance:
                try:
                    result = mission.run(episodes, progress=advance)
                except KeyboardInterrupt as e:
                    stopped = e
                except DmarlError as e:
                    flight_failed = True
                    raise type(e)(f"{e}; {_after_a_stop(mission, path)}") from None
                except RecordingWriteError:
                    flight_failed = True
                    raise
                except OSError as e:  # not the recording's (a link's, a library's file): it is closed
                    flight_failed = True
                    where = f"{e.filename}: " if e.filename else ""
                    raise DmarlError(f"{where}{e.strerror or e}; {_after_a_stop(mission, path)}") from e
    except RecordingWriteError as e:  # the recording's own file (its close failed the same way)
        if e.errno not in _DISK_FULL:
            raise
        flight_failed = True
        raise RecordingError(_after_a_full_disk(mission, path, e)) from None
    finally:
        try:
            env.close()
        except DmarlError:
            # After a stopped or failed flight the landings were already tried and each failure is
            # a Fault event the flight's own line names; a drone that still cannot be reached
            # while closing must not replace that line.
            if not flight_failed and stopped is None:
                raise
    unkept = _store_failure(env)
    if unkept is not None:  # the flight is the same without the store: a note, once
        typer.echo(f"note: {unkept}", err=True)
    if stopped is not None:
        reason = stop_reason(stopped)
        typer.echo(f"{reason}: {_after_a_stop(mission, path)}", err=True)
        raise typer.Exit(EXIT_TERMINATED if isinstance(stopped, Terminated) else EXIT_INTERRUPTED)
    summary = summary_dict(cfg, result)
    summary["policy"] = pol.name
    summary["recording"] = str(path)
    summary["size_bytes"] = path.stat().st_size
    if as_json:
        typer.echo(json_dump(summary))
        return
    out_console = text_console(soft_wrap=True)
    cov = ", ".join(f"{face} {100 * c:.0f}%" for face, c in summary["coverage"].items())
    out_console.print(
        styled(
            ("dmarl fly", "bold"),
            f" {cfg.preset}: {counted(len(cfg.drones), 'drone')} ({', '.join(cfg.agents)}), "
            f"policy {pol.name}\n"
            f"  episodes {summary['episodes']}, steps {summary['steps']}, pictures {summary['pictures']}, "
            f"new features {summary['new_features']}\n"
            f"  coverage per face (last episode): {cov}\n"
            f"  recording {path} ({human_size(summary['size_bytes'])}), {result.wall_s:.1f} s",
        )
    )


_DISK_FULL = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


def _store_failure(env: Any) -> str | None:
    """Why the view store of ``env``'s simulated drones stopped keeping entries (a full
    disk: ``ViewStore.write_failure``), or None."""
    from dmarl.world.viewcache import ViewCache

    for link in env.links.values():
        views = getattr(link, "views", None)
        store = views.store if isinstance(views, ViewCache) else None
        if store is not None and store.write_failure is not None:
            return store.write_failure
    return None


def _landed(mission: Any) -> str:
    if not mission.landing_failures:
        return "every drone landed"
    return "landing FAILED for " + ", ".join(mission.landing_failures) + " (see the Fault events)"


def _after_a_full_disk(mission: Any, path: Path, e: OSError) -> str:
    """A recording its disk could not take more of: said as such, with what saves the rest
    (it said only "No space left on device; check the path, its permissions and free
    space", naming no file, though the recording was left open and recover could close it)."""
    landed = "" if mission is None else f"{_landed(mission)}; "
    t = None if mission is None else mission.recorded
    if t is None or (t.steps == 0 and t.pictures == 0):
        # recover refuses a recording of no step and no picture ("nothing to recover")
        return (
            f"cannot write recording {path}: {e.strerror or e}; {landed}it holds no step yet "
            f"(nothing `dmarl recover` could save): free some space, remove {path} and fly again"
        )
    return (
        f"cannot write recording {path}: {e.strerror or e}; {landed}the recording "
        f"holds what was written before and is not closed: free some space, then `dmarl recover "
        f"{path} --out FIXED.mcap` writes a closed copy of it"
    )


def _after_a_stop(mission: Any, path: Path) -> str:
    """What a stopped flight left: the drones, and a recording that needs nothing."""
    landed = _landed(mission)
    t = mission.recorded
    stopped = (
        f", episode {t.stopped_episode} closed at the step it had reached"
        if t.stopped_episode is not None
        else ""
    )
    return (
        f"{landed}; {path} is closed and complete ({counted(t.episodes_closed, 'episode')}, "
        f"{counted(t.steps, 'step')}, {counted(t.pictures, 'picture')}{stopped}): nothing to recover"
    )


def inspect(
    recording: Annotated[Path, typer.Argument(help="An .mcap recording.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print as JSON.")] = False,
) -> None:
    """Summarise a recording and give its verdict (exit 1 when `dmarl doctor` would find a problem)."""
    from rich.table import Table

    from dmarl.log.mcap_io import open_recording, summarize
    from dmarl.replay.doctor import diagnose

    rec = open_recording(recording)
    info = summarize(rec)
    report = diagnose(rec, decode_pictures=False)
    info["sound"] = report.ok
    info["verdict"] = {"problems": [str(p) for p in report.problems], "notes": list(report.notes)}
    if as_json:
        typer.echo(json_dump(info))
    else:
        console = text_console(soft_wrap=True)
        state = {"complete": "complete", "incomplete": "INCOMPLETE", "damaged": "DAMAGED"}[rec.state]
        if info["status"] not in (None, "completed"):
            state += f", stopped ({info['status']})"
        console.print(
            styled(
                (str(recording), "bold"),
                f" ({human_size(int(info['size_bytes']))}, {state})\n"
                f"  preset {info['preset']}, drones {', '.join(info['drones']) or 'none'}, "
                f"episodes {info['episodes']}, "
                f"steps {info['steps']}, pictures {info['pictures']}, "
                f"duration {info['duration_s']:.1f} s (log time)",
            )
        )
        table = Table("channel", "messages")
        for topic, n in sorted(info["channels"].items()):
            table.add_row(topic, str(n))
        show_table(table)
        if report.ok:
            console.print(styled(("sound", "green"), ": `dmarl doctor` finds no problem"))
        else:
            more = (
                f" (+{len(report.problems) - 1} more: `dmarl doctor` lists them)"
                if len(report.problems) > 1
                else ""
            )
            console.print(styled(("not sound", "red"), f": {report.problems[0]}{more}"))
    if not report.ok:
        raise typer.Exit(code=1)


def recover(
    recording: Annotated[Path, typer.Argument(help="A crashed, stopped or damaged (or any) recording.")],
    out: Annotated[
        Path,
        typer.Option(parser=output_file, metavar="<path>", help="Where to write the repaired recording."),
    ],
    as_json: Annotated[bool, typer.Option("--json", help="Print the report as JSON.")] = False,
) -> None:
    """Write a complete, closed recording (one `dmarl doctor` accepts) from what another holds."""
    from dataclasses import asdict

    from dmarl.log.mcap_io import part_path
    from dmarl.log.mcap_io import recover as do_recover
    from dmarl.replay.doctor import diagnose

    if out.exists():
        raise ConfigError(f"{out} already exists: choose another --out")
    if out.resolve() == recording.resolve():
        raise ConfigError("--out must differ from the input: the original is never modified")
    # a folder that cannot be made is refused now, naming --out; recover makes it only when it
    # has something to write
    writable_file(out, "recovered recording", ".mcap", make_folder=False, also=[part_path(out)])
    report = do_recover(recording, out, check=lambda p: [str(x) for x in diagnose(p).problems])
    if as_json:
        typer.echo(json_dump(asdict(report)))
        return
    done = [f"recovered {counted(report.steps, 'step')} and {counted(report.captures, 'picture')} into {out}"]
    if report.episode_closed is not None:
        done.append(f"closed the open episode ({report.episode_closed})")
    if report.mission_end_added:
        done.append(f"added the MissionEnd ({report.status})")
    if report.dropped_events:
        done.append(f"dropped the partial step in flight ({counted(report.dropped_events, 'event')})")
    if report.lost_bytes:
        done.append(
            f"{counted(report.lost_bytes, 'byte')} at the end of {recording} could not be read (not copied)"
        )
    typer.echo("; ".join(done) + f". `dmarl doctor` accepts {out}.")


def register(app: typer.Typer) -> None:
    app.command()(fly)
    app.command()(inspect)
    app.command()(recover)
