"""``dmarl reconstruct``: a COLMAP model, a PLY and scores from a recording (or a folder).

Thin: parse options, call :mod:`dmarl.recon.recording` / :mod:`dmarl.recon.batch`, print a
short rich summary (or JSON). pycolmap and numpy are imported inside the command, so
``dmarl --help`` stays fast. Errors are ``DmarlError``s; the app's ``main`` prints them.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import typer

from dmarl.commands.common import (
    json_dump,
    progress_bar,
    show_table,
    stage_reporter,
    styled,
    text_console,
)
from dmarl.errors import ReconstructionError
from dmarl.words import counted

_STAGE_TEXT = {
    "read": "reading the recording",
    "write": "writing pictures",
    "extract": "SIFT extraction",
    "match": "matching pairs",
    "map": "mapping",
    "export": "exporting the model",
    "dense": "dense stereo (CUDA)",
    "densify": "densifying on the CPU",
    "score": "scoring against the true scene",
}
CPU_DENSE_NOTE = "pycolmap has no CUDA here: no patch-match stereo; the model was densified on the CPU"


def reconstruct(
    path: Annotated[Path, typer.Argument(help="A .mcap recording, or a folder of them with --all.")],
    out: Annotated[
        Path | None, typer.Option(help="Folder for the model (default: beside the recording).")
    ] = None,
    poses: Annotated[
        str,
        typer.Option(
            help="auto (picked: prior for real links or commanded poses, else known; free without "
            "poses), known (triangulate with the recorded poses), prior (SfM, aligned to the recorded "
            "poses' centres and orientations) or free (SfM, aligned to their centres)."
        ),
    ] = "auto",
    pairs: Annotated[
        str | None,
        typer.Option(
            help="exhaustive, spatial, sequential or overlap (known poses) pairing. Default: picked."
        ),
    ] = None,
    extractor: Annotated[str, typer.Option(help="SIFT implementation: opencv or colmap.")] = "opencv",
    matcher: Annotated[
        str,
        typer.Option(
            help="Known poses: guided (nearest neighbours among the keypoints the poses allow) "
            "or colmap (COLMAP's matcher over every keypoint, then filtered by the poses)."
        ),
    ] = "guided",
    mapper: Annotated[str, typer.Option(help="Free-pose mapper: incremental or global.")] = "incremental",
    tau: Annotated[float, typer.Option(help="F-score distance threshold, metres.")] = 0.02,
    all_: Annotated[bool, typer.Option("--all", help="Rebuild every recording in the folder PATH.")] = False,
    jobs: Annotated[
        int | None, typer.Option(min=1, help="--all: models built at once (default: cores / 2).")
    ] = None,
    force: Annotated[bool, typer.Option(help="--all: rebuild up-to-date models too.")] = False,
    engine: Annotated[
        str, typer.Option(help="--all: process (local pool) or ray (optional extra).")
    ] = "process",
    dense: Annotated[
        str,
        typer.Option(help="auto (CUDA patch-match, else the CPU densifier), cuda, cpu or off."),
    ] = "auto",
    seed: Annotated[int, typer.Option(help="Seed of COLMAP's RANSAC and mapper.")] = 0,
    threads: Annotated[
        int | None,
        typer.Option(
            min=1,
            help="Threads per model (default: all cores; with --all, cores / jobs). COLMAP gives "
            "the same model for a seed only on one thread: --threads 1 for a reproducible build.",
        ),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", help="Show COLMAP's own log.")] = False,
) -> None:
    """Rebuild a COLMAP model (and PLY) from a recording; score it if the flight was simulated.

    A simulated recording is scored against the true scene. Outputs go beside the recording:
    <stem>.colmap/, <stem>.ply, <stem>.recon.json.
    """
    from dmarl.recon.data import (
        DENSE_MODES,
        EXTRACTORS,
        MAPPERS,
        MATCHERS,
        PAIR_MODES,
        POSE_MODES,
        ReconOptions,
    )

    if poses != "auto" and poses not in POSE_MODES:
        raise ReconstructionError(f"bad --poses {poses!r}: expected auto, {', '.join(POSE_MODES)}")
    if pairs is not None and pairs not in PAIR_MODES:
        raise ReconstructionError(f"bad --pairs {pairs!r}: expected one of {', '.join(PAIR_MODES)}")
    if mapper not in MAPPERS:
        raise ReconstructionError(f"bad --mapper {mapper!r}: expected one of {', '.join(MAPPERS)}")
    if extractor not in EXTRACTORS:
        raise ReconstructionError(f"bad --extractor {extractor!r}: expected one of {', '.join(EXTRACTORS)}")
    if matcher not in MATCHERS:
        raise ReconstructionError(f"bad --matcher {matcher!r}: expected one of {', '.join(MATCHERS)}")
    if dense not in DENSE_MODES:
        raise ReconstructionError(f"bad --dense {dense!r}: expected one of {', '.join(DENSE_MODES)}")
    if engine not in ("process", "ray"):
        raise ReconstructionError(f"bad --engine {engine!r}: expected process or ray")
    if not (math.isfinite(tau) and tau > 0):
        raise ReconstructionError(f"bad --tau {tau}: expected a positive, finite distance in metres")
    options = ReconOptions(
        poses=None if poses == "auto" else poses,  # type: ignore[arg-type]  # checked above
        pairs=pairs,
        mapper=mapper,
        extractor=extractor,
        matcher=matcher,  # type: ignore[arg-type]  # checked above
        dense=dense,
        seed=seed,
        verbose=verbose,
        num_threads=-1 if threads is None else threads,
    )
    if all_:
        _reconstruct_all(path, out, options, tau, jobs, force, engine, as_json)
        return
    if engine != "process" or jobs is not None:
        raise ReconstructionError(
            "--engine and --jobs share out the rebuilds of --all (a folder of recordings): "
            "add --all, or drop them for one recording (--threads sets its cores)"
        )
    if path.is_dir():
        raise ReconstructionError(
            f"{path} is a folder: give a recording, or add --all to rebuild every one in it"
        )
    summary = _reconstruct_one(path, out, options, tau, verbose)
    if as_json:
        typer.echo(json_dump(summary))
    else:
        _print_summary(summary)


def _reconstruct_one(path: Path, out: Path | None, options: Any, tau: float, quiet: bool) -> dict[str, Any]:
    from dmarl.recon.recording import rebuild_recording

    with stage_reporter(quiet) as report:
        return rebuild_recording(
            path,
            out,
            options,
            tau,
            on_stage=lambda stage: report(f"{path.name}: {_STAGE_TEXT.get(stage, stage)}"),
        )


def _fmt(x: Any, nd: int = 3) -> str:
    return "-" if x is None else f"{x:.{nd}f}" if isinstance(x, float) else str(x)


def _mm(x: Any) -> str:
    """A length in metres, printed in mm (the summary's other lengths are in mm too)."""
    if x is None:
        return "-"
    return f"{x * 1000:.1f} mm" if abs(x) >= 0.01 else f"{x * 1000:.2f} mm"


def _print_summary(s: dict[str, Any]) -> None:
    from rich.table import Table

    con = text_console(soft_wrap=True)
    con.print(styled(("dmarl reconstruct", "bold"), f" {s['recording']}"))
    con.print(f"  choice: {s['choice']}")
    con.print(
        f"  pictures {s['pictures']} (of {s['captures']} captures), registered {s['registered']}, "
        f"3D points {s['points']}, mean reprojection error {s['mean_reprojection_error_px']:.3f} px, "
        f"mean track length {s['mean_track_length']:.2f}"
    )
    joined = "one connected model" if s["connected"] else f"NOT one connected model: {s['model_sizes']}"
    con.print(
        f"  pairs matched {s['pairs_matched']}, verified {s['pairs_verified']}; "
        f"models {s['models']} ({joined})"
    )
    for ce in s.get("center_error") or []:
        con.print(
            f"  model {ce['model']}: camera centres after similarity alignment: "
            f"median {_mm(ce['median_m'])}, max {_mm(ce['max_m'])} over {counted(ce['cameras'], 'camera')}"
        )
    pe, le = s.get("pose_error"), s.get("logged_pose_error")
    if pe and le and pe.get("cameras"):
        con.print(
            f"  camera poses against the simulator's truth: position mean {_mm(pe['position_mean_m'])}, "
            f"rotation mean {_fmt(pe['rotation_mean_deg'], 3)} deg (the logged poses: "
            f"{_mm(le['position_mean_m'])}, {_fmt(le['rotation_mean_deg'], 3)} deg)"
        )
    if s.get("sift_from_store"):
        con.print(
            f"  SIFT of {s['sift_from_store']} of {counted(s['pictures'], 'picture')} read back from "
            "the view store "
            "(described by an earlier rebuild; dmarl cache info)"
        )
    secs = ", ".join(f"{k} {v:.1f}" for k, v in s["seconds"].items())
    con.print(f"  seconds: {secs}")
    cpu = ", ".join(f"{k} {v:.1f}" for k, v in (s.get("cpu_seconds") or {}).items())
    con.print(f"  CPU seconds (all threads): {cpu}")
    score = s.get("score")
    if score:
        t = Table(title=f"scores at tau = {score['tau_m'] * 100:g} cm (true scene)", show_edge=False)
        for col in ("surface", "points", "samples", "accuracy (m)", "precision", "completeness", "F-score"):
            t.add_column(col, justify="right" if col != "surface" else "left")
        rows = [("flown faces " + ",".join(score["flown_faces"]), score["flown"])]
        rows += [(k, v) for k, v in score["faces"].items()]
        rows.append(("all seen surface", score["seen_surface"]))
        for name, f in rows:
            t.add_row(
                name,
                str(f["points"]),
                str(f["samples"]),
                _fmt(f["accuracy_m"], 4),
                _fmt(f["precision"]),
                _fmt(f["completeness"]),
                _fmt(f["fscore"]),
            )
        show_table(t)
    elif s.get("simulated") is False:
        con.print("  not a simulated recording: no ground truth to score against")
    for note in s.get("notes") or []:
        con.print(f"  note: {note}")
    if s["dense"] == "cpu":
        con.print(f"  {CPU_DENSE_NOTE}: {counted(s['dense_points'], 'dense point')}")
    con.print(f"  model {s['project']}  point cloud {s['ply']} ({counted(s['cloud_points'], 'point')})")


def _reconstruct_all(
    folder: Path,
    out: Path | None,
    options: Any,
    tau: float,
    jobs: int | None,
    force: bool,
    engine: str,
    as_json: bool,
) -> None:
    from dataclasses import asdict

    from rich.table import Table

    from dmarl.recon import colmap
    from dmarl.recon.batch import find_recordings, rebuild_all

    total = len(find_recordings(folder))
    if total == 0:
        raise ReconstructionError(f"{folder} holds no .mcap recordings: nothing to rebuild")
    with progress_bar("rebuilding", total, quiet=as_json) as advance:
        done = [0]

        def on_done(_row: Any) -> None:
            done[0] += 1
            advance(done[0], total)

        rows = rebuild_all(
            folder,
            out,
            options,
            tau,
            jobs=jobs,
            force=force,
            engine=engine,  # type: ignore[arg-type]  # checked by the caller
            on_done=on_done,
        )
    if as_json:
        typer.echo(json_dump([asdict(r) for r in rows]))
    else:
        t = Table(title=f"dmarl reconstruct --all {folder}", show_edge=False)
        for col in ("recording", "status", "pictures", "registered", "points", "F-score", "seconds"):
            t.add_column(col, justify="left" if col in ("recording", "status") else "right")
        for r in rows:
            t.add_row(
                Path(r.recording).name,
                r.status,
                _fmt(r.pictures),
                _fmt(r.registered),
                _fmt(r.points),
                _fmt(r.fscore),
                _fmt(r.seconds, 1),
            )
        show_table(t)
        con = text_console(soft_wrap=True)
        for r in rows:
            if r.status in ("failed", "refused"):
                con.print(f"  {Path(r.recording).name}: {r.message}")
            for note in r.notes if r.status == "built" else ():
                if not note.startswith("pycolmap has no CUDA"):  # said once, below
                    con.print(f"  {Path(r.recording).name}: {note}")
        if options.dense == "auto" and not colmap.has_cuda() and any(r.status == "built" for r in rows):
            con.print(
                "pycolmap has no CUDA here: models in the world frame (known or prior poses) are "
                "densified on the CPU, free-pose ones stay sparse"
            )
    if any(r.status in ("failed", "refused") for r in rows):
        raise typer.Exit(code=1)


def register(app: typer.Typer) -> None:
    """Add ``reconstruct`` to the app."""
    app.command("reconstruct")(reconstruct)
