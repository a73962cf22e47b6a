"""``dmarl replay`` (refold, verify, what-if), ``dmarl view`` (Rerun) and ``dmarl doctor``.

Thin commands: each opens the recording, calls one library function (dmarl.replay,
dmarl.viz.rerun_view) and prints a short rich summary or JSON. Heavy imports happen inside
the commands. ``replay`` and ``view`` first check the recording as ``doctor`` does and refuse
one with a problem in one line (exit 1; ``dmarl recover`` makes a sound copy). A divergence
(replay --verify) or a problem (doctor) exits with code 1.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from dmarl.commands.common import (
    json_dump,
    progress_bar,
    show_table,
    sound_recording,
    styled,
    text_console,
    writable_file,
)
from dmarl.errors import ConfigError, RecordingError
from dmarl.words import counted

if TYPE_CHECKING:
    from dmarl.replay.replayer import ReplayResult, Selection

RecordingArg = Annotated[Path, typer.Argument(help="An .mcap recording.")]


def _result_dict(path: Path, res: ReplayResult, with_steps: bool) -> dict[str, Any]:
    out: dict[str, Any] = {
        "recording": str(path),
        "preset": res.cfg.preset,
        "drones": list(res.cfg.agents),
        "links": list(res.links),
        "events": res.events,
        "replay_s": round(res.wall_s, 4),
        "log_s": res.log_s,
        "episodes": [e.to_dict() for e in res.episodes],
    }
    if with_steps:
        out["steps"] = [
            {
                "episode": o.step.episode,
                "step": o.step.step,
                "drone": o.step.drone,
                "mission_step": o.mission_step,
                "action": o.step.action,
                "cell": list(o.step.cell_after),
                "illegal": o.step.illegal,
                "reward": o.step.reward,
                "reward_recomputed": o.parts.reward,
                "case": o.parts.case,
                "n_new": o.parts.n_new,
                "return": o.ret_logged,
                "database_size": o.database_size,
            }
            for o in res.steps
        ]
    if res.what_if is not None:
        out["what_if"] = {
            "changes": {k: {"recorded": a, "what_if": b} for k, (a, b) in res.what_if_changes.items()},
            "returns": [r.to_dict() for r in res.what_if],
        }
    if res.verify is not None:
        out["verify"] = res.verify.to_dict()
    return out


def replay(
    recording: RecordingArg,
    verify: Annotated[
        bool,
        typer.Option("--verify", help="Recompute rewards, action probabilities and (simulated) pictures."),
    ] = False,
    reward_config: Annotated[
        Path | None,
        typer.Option(help="What-if: TOML with a \\[reward] table; returns under it, side by side."),
    ] = None,
    drone: Annotated[str | None, typer.Option(help="Only this drone.")] = None,
    start: Annotated[
        int | None, typer.Option(min=0, help="First step (within each episode) to show.")
    ] = None,
    end: Annotated[int | None, typer.Option(min=0, help="Last step (within each episode) to show.")] = None,
    rate: Annotated[
        float | None,
        typer.Option(
            min=0.0, help="Stream to a Rerun viewer at this multiple of real time (0 = as fast as possible)."
        ),
    ] = None,
    no_render: Annotated[
        bool, typer.Option("--no-render", help="With --verify: do not re-render pictures.")
    ] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """Refold a recording step by step (visits, database, returns); --verify proves it reproduces."""
    from dmarl.replay.replayer import Selection, event_total, recording_config
    from dmarl.replay.replayer import replay as run_replay
    from dmarl.replay.whatif import load_reward_config

    rec = sound_recording(recording)
    cfg = recording_config(rec)
    sel = Selection(drone, start, end).check(cfg)
    reward_cfg = load_reward_config(reward_config, cfg) if reward_config is not None else None
    observer = None
    viewer = None
    if rate is not None:
        from dmarl.viz import rerun_view

        viewer = rerun_view.LiveViewer(recording, rec, cfg, rate)
        observer = viewer.observe
    total = event_total(rec)
    with progress_bar("replaying", total, quiet=as_json or rate is not None) as advance:
        res = run_replay(
            rec,
            sel,
            verify=verify,
            rerender=not no_render,
            reward_cfg=reward_cfg,
            observer=observer,
            progress=lambda n: advance(n, total),
        )
    if viewer is not None:
        viewer.close()
    nothing = _selects_nothing(recording, sel, res)
    if res.verify is not None and res.verify.checked["steps"] == 0 and res.verify.checked["pictures"] == 0:
        if nothing is not None:  # the recording has steps; the selection took none of them
            raise ConfigError(f"{nothing}: nothing to verify; choose steps within that range")
        raise RecordingError(f"{recording} holds no steps or pictures: there is nothing to verify")
    if nothing is not None:
        typer.echo(f"note: {nothing}: only the episodes' totals are shown", err=True)
    if as_json:
        typer.echo(json_dump(_result_dict(recording, res, not sel.everything)))
    else:
        _print(recording, res, not sel.everything)
    if res.verify is not None and not res.verify.ok:
        raise typer.Exit(code=1)


def _selects_nothing(recording: Path, sel: Selection, res: ReplayResult) -> str | None:
    """What to say when --drone/--start/--end select no step of a recording that has some
    (``--verify --start 50`` said the recording held no steps), else None."""
    lengths = [max((t.steps for t in e.drones.values()), default=0) for e in res.episodes]
    if sel.everything or res.steps or not any(lengths):
        return None
    given = [
        f"{flag} {value}"
        for flag, value in (("--drone", sel.drone), ("--start", sel.start), ("--end", sel.end))
        if value is not None
    ]
    n = len(lengths)
    return (
        f"{' '.join(given)} selects no step of {recording} (its {n} episode{'s' if n != 1 else ''} "
        f"number{'s' if n == 1 else ''} steps from 0, the start picture, to at most {max(lengths)})"
    )


def _print(path: Path, res: ReplayResult, with_steps: bool) -> None:
    from rich.table import Table

    con = text_console(soft_wrap=True)
    con.print(
        styled(
            ("dmarl replay", "bold"),
            f" {path}: preset {res.cfg.preset}, drones {', '.join(res.cfg.agents)}, "
            f"{counted(res.events, 'event')} refolded in {res.wall_s:.2f} s "
            f"(flight: {res.log_s:.0f} s of log time)",
        )
    )
    if with_steps and res.steps:
        steps = Table("ep", "step", "drone", "act", "cell", "reward", "recomp", "case", "new", "return", "db")
        for o in res.steps:
            s = o.step
            cell = f"{s.cell_after[0]},{s.cell_after[1]}"
            action = "illegal" if s.illegal else "LRUD"[s.action]
            steps.add_row(
                str(s.episode), str(s.step), s.drone, action, cell, f"{s.reward:.3f}",
                f"{o.parts.reward:.3f}", o.parts.case, str(o.parts.n_new), f"{o.ret_logged:.3f}",
                str(o.database_size),
            )  # fmt: skip
        show_table(steps)
    elif with_steps:
        longest = max((t.steps for e in res.episodes for t in e.drones.values()), default=0)
        con.print(
            f"  no step lies in the selection: the recording's drone episodes have at most {longest} "
            f"steps, numbered 1..{longest} within each episode"
        )
    what_if = {(r.episode, r.drone): r for r in res.what_if or []}
    cols = ["episode", "drone", "steps", "pictures", "new features", "coverage", "return"]
    if res.what_if is not None:
        cols.append("what-if return")
    table = Table(*cols)
    for e in res.episodes:
        for d, t in e.drones.items():
            if with_steps and res.steps and d not in {o.step.drone for o in res.steps}:
                continue
            row = [str(e.episode), d, str(t.steps), str(t.pictures), str(t.new_features),
                   f"{100 * t.coverage:.0f}%", f"{t.return_logged:.3f}"]  # fmt: skip
            if res.what_if is not None:
                w = what_if.get((e.episode, d))
                row.append("" if w is None else f"{w.what_if:.3f}")
            table.add_row(*row)
    show_table(table)
    if res.what_if_changes:
        con.print(
            "what-if: " + ", ".join(f"reward.{k} {a} -> {b}" for k, (a, b) in res.what_if_changes.items())
        )
    elif res.what_if is not None:
        con.print("what-if: the reward config is the recording's own (returns are the logged ones)")
    v = res.verify
    if v is None:
        return
    c = v.checked
    if c.get("source_pictures"):  # a flight inside a recording: its pictures are the source's takes
        pictures = (
            f", {counted(c['pictures'], 'picture')} ({c['source_pictures']} checked against the source "
            "recording's takes)"
        )
    elif c["renders"]:
        stored = c["renders"] - c["computed"]
        pictures = (
            f", {counted(c['pictures'], 'picture')} ({counted(c['renders'], 'view')}: {c['computed']} "
            f"rendered and described again, {stored} read back from the view store)"
        )
    else:  # --no-render, or pictures no oracle reproduces: said as not checked above
        pictures = ""
    checked = (
        f"{counted(c['steps'], 'step')} and rewards, "
        f"{counted(c['probabilities'], 'action probability', 'action probabilities')}{pictures}"
    )
    for why in v.skipped:
        con.print(styled(("not checked", "yellow"), f": {why}"))
    if v.ok:
        con.print(styled(("verify: OK", "green"), f" - {checked} reproduce"))
    else:
        more = f" (+{len(v.divergences) - 1} more)" if len(v.divergences) > 1 else ""
        con.print(styled(("verify: FAILED", "red"), f" - first divergence: {v.first}{more}"))
        if v.hint:
            con.print(styled(("hint", "yellow"), f": {v.hint}"))


def view(
    recording: RecordingArg,
    save: Annotated[
        Path | None, typer.Option(help="Write an .rrd file here instead of opening the viewer.")
    ] = None,
) -> None:
    """Review a recording in the Rerun viewer (or save an .rrd headless with --save)."""
    if save is not None and save.suffix.lower() != ".rrd":  # as --heatmap takes .PNG
        raise ConfigError(f"--save {save}: expected a path ending in .rrd")
    rec = sound_recording(recording)  # before importing rerun: a bad file is refused at once
    if save is not None:  # its folder made and checked before rerun starts (rerun's own refusal
        writable_file(save, "Rerun file")  # came with its log's WARN lines after dmarl's)
    from dmarl.replay.replayer import event_total
    from dmarl.viz import rerun_view

    total = event_total(rec)
    done = [0]
    with progress_bar("logging to rerun", total) as advance:

        def on_event(_event: Any) -> None:
            done[0] += 1
            advance(done[0], total)

        if save is not None:
            res = rerun_view.write_rrd(recording, save, on_event=on_event)
        else:
            res = rerun_view.spawn_viewer(recording, on_event=on_event)
    cloud = f", reconstruction {counted(res.cloud_points, 'point')}" if res.cloud_points else ""
    where = f"wrote {res.path}" if res.path is not None else "sent to the Rerun viewer"
    typer.echo(f"{where}: {counted(res.events, 'event')} in {res.seconds:.2f} s{cloud}")
    if res.cloud_note:
        typer.echo(f"note: {res.cloud_note}", err=True)


def doctor(
    recording: RecordingArg,
    no_decode: Annotated[bool, typer.Option("--no-decode", help="Do not decode the pictures.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the report as JSON.")] = False,
) -> None:
    """Validate a recording (schemas, time, steps, pictures, metadata, episodes); list every problem."""
    from dmarl.log.mcap_io import recording_file
    from dmarl.replay.doctor import diagnose

    recording_file(recording)  # missing, a folder, unreadable: one line, no report of nothing
    report = diagnose(recording, decode_pictures=not no_decode)
    if as_json:
        typer.echo(json_dump(report.to_dict()))
    else:
        con = text_console(soft_wrap=True)
        c = report.counts
        con.print(
            styled(
                ("dmarl doctor", "bold"),
                f" {recording}: {counted(c.get('Step', 0), 'step')}, "
                f"{counted(c.get('Capture', 0), 'picture')}, {counted(c.get('EpisodeStart', 0), 'episode')}, "
                f"{counted(c.get('channels', 0), 'channel')}",
            )
        )
        for note in report.notes:
            con.print(f"  note: {note}")
        for p in report.problems:
            con.print(styled("  ", ("problem", "red"), f" {p.check}: {p.message}"))
        if report.ok:
            con.print(styled(("no problems found", "green")))
        else:
            con.print(styled((counted(len(report.problems), "problem"), "red")))
    if not report.ok:
        raise typer.Exit(code=1)


def register(app: typer.Typer) -> None:
    """Add this group's commands to the app."""
    app.command()(replay)
    app.command()(view)
    app.command()(doctor)
