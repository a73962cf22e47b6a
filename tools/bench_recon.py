"""Benchmark of `dmarl reconstruct`: what a mission's pictures are worth as a 3D model.

On one simulated scene (same config and seed for every run):

1. **policies**: a sweep of every cell, the random policy and the trained policy
   (``default``: the shipped checkpoint, or sweep where none ships) each fly one recorded
   episode; each recording is rebuilt with known poses: pictures, registered, points,
   F-score / completeness / precision at tau, seconds.
2. **poses**: the sweep recording rebuilt with known poses, free poses (incremental) and free
   poses (global): time, models (one connected model?), camera-centre error after
   similarity alignment, F-score.
3. **joining faces**: free poses on the sweep pictures plus ``--transitions`` viewpoints on
   the arc around each corner between flown faces (world.corner_transition_poses),
   rendered by the simulator: does SfM now make one connected model?
4. **pairing** (``--pairs-preset``, default house): the sweep recording of that preset
   rebuilt with exhaustive and with spatial pairing: matching time, pairs, F-score.

0. **known poses** (``known``): the default known-pose rebuild of the sweep recording, read,
   rebuilt and scored, next to the baseline (the pipeline as it was: COLMAP's SIFT, every
   pair, RANSAC verification, densifier stride 3), medians of ``--repeats``; and
   (``choices``) the default with one option changed at a time (docs/reconstruct.md).
   Every rebuild runs with the view store off (SIFT extracted each time), but the
   ``warm`` rows: the default once more with the pictures' SIFT already in a store of the
   benchmark's own (a second rebuild of the same recording), in process and as a command.

Recordings go through the real writer and reader. Run:
``.venv/bin/python tools/bench_recon.py [--preset paper-boxes] [--out bench.json]``.
Timings are wall-clock on whatever the machine is doing; user CPU seconds are printed too.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from benchlib import machine_reference_ms

from dmarl.config import MissionConfig, preset
from dmarl.learning.policies import load_policy
from dmarl.log.mcap_io import RecordingWriter
from dmarl.mission import Mission, recording_metadata
from dmarl.recon import known
from dmarl.recon.data import ImageInput, PairMode, ReconOptions
from dmarl.recon.pipeline import reconstruct
from dmarl.recon.recording import load_pictures, rebuild_recording, score_result
from dmarl.world.render import Renderer
from dmarl.world.scene import build_scene
from dmarl.world.store import ViewStore
from dmarl.world.viewpoints import corner_transition_poses


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    c = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime + c.ru_utime + c.ru_stime


def fly(cfg: MissionConfig, policy: str, path: Path) -> str:
    pol = load_policy(policy, cfg, seed=cfg.seed)
    attachments = (
        [] if pol.checkpoint is None else [("policy.safetensors", "application/octet-stream", pol.checkpoint)]
    )
    with RecordingWriter(path, recording_metadata(cfg, pol), attachments) as writer:
        Mission(cfg, pol, sink=writer).run(1)
    return pol.name


def row(summary: dict[str, Any]) -> dict[str, Any]:
    keys = (
        "captures",
        "pictures",
        "registered",
        "points",
        "fscore",
        "completeness",
        "precision",
        "accuracy_m",
    )
    out = {k: summary.get(k) for k in keys}
    out.update(
        poses=summary["poses"],
        pairs=summary["pairs"],
        models=summary["models"],
        connected=summary["connected"],
        pairs_matched=summary["pairs_matched"],
        seconds=summary["seconds"],
        cpu_seconds=summary.get("cpu_seconds"),
        sift_from_store=summary.get("sift_from_store"),
        center_error=summary.get("camera_center_error"),
    )
    return out


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def bench_policies(cfg: MissionConfig, tmp: Path, tau: float) -> tuple[dict[str, Any], Path]:
    out: dict[str, Any] = {}
    sweep_path = tmp / "sweep.mcap"
    for policy in ("sweep", "random", "default"):
        path = tmp / f"{policy}.mcap"
        name = fly(cfg, policy, path)
        t0 = time.perf_counter()
        s = rebuild_recording(path, tmp / "models", ReconOptions(poses="known"), tau, store=None)
        out[policy] = {"policy": name, **row(s), "wall_s": round(time.perf_counter() - t0, 2)}
        log(f"policy {policy:8s} ({name}): {json.dumps(out[policy])}")
    return out, sweep_path


def bench_poses(sweep: Path, tmp: Path, tau: float) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for label, opts in (
        ("known-sparse", ReconOptions(poses="known", dense="off")),
        ("known-cpu-dense", ReconOptions(poses="known", dense="cpu")),
        ("free-incremental", ReconOptions(poses="free", mapper="incremental", dense="off")),
        ("free-global", ReconOptions(poses="free", mapper="global", dense="off")),
    ):
        c0, t0 = cpu_s(), time.perf_counter()
        s = rebuild_recording(sweep, tmp / f"poses-{label}", opts, tau, store=None)
        out[label] = {**row(s), "wall_s": round(time.perf_counter() - t0, 2), "cpu_s": round(cpu_s() - c0, 2)}
        log(f"poses {label:17s}: {json.dumps(out[label])}")
    return out


BASELINE = ReconOptions(
    poses="known", pairs="exhaustive", extractor="colmap", verify="ransac", densify_stride=3
)
"""The known-pose rebuild as it was: COLMAP's SIFT, every pair, RANSAC, densifier stride 3."""

CHOICES: tuple[tuple[str, dict[str, Any]], ...] = (
    ("default (opencv SIFT 0.03, overlap pairs of 6 partners, guided matching, no point BA, stride 4)", {}),
    ("sift_contrast 0.02", {"sift_contrast": 0.02}),
    ("sift_contrast 0.04", {"sift_contrast": 0.04}),
    ("max_features 2500", {"max_features": 2500}),
    ("overlap_neighbors 8", {"overlap_neighbors": 8}),
    ("pairs exhaustive", {"pairs": "exhaustive"}),
    ("verify ransac", {"verify": "ransac"}),
    ("matcher colmap (every keypoint, then filtered by the poses)", {"matcher": "colmap"}),
    ("point_refinements 5 (COLMAP's default)", {"point_refinements": 5}),
    ("densify_stride 3", {"densify_stride": 3}),
    ("extractor colmap", {"extractor": "colmap"}),
)
"""One change at a time from the default (docs/reconstruct.md's table)."""


@contextlib.contextmanager
def view_store(folder: Path | None) -> Iterator[dict[str, str]]:
    """The view store for the rebuilds inside: ``folder``, or off (None); yields the
    environment for a command run meanwhile."""
    names = ("DMARL_CACHE", "DMARL_CACHE_DIR")
    saved = {k: os.environ.get(k) for k in names}
    if folder is None:
        os.environ["DMARL_CACHE"] = "off"
    else:
        os.environ["DMARL_CACHE"], os.environ["DMARL_CACHE_DIR"] = "on", str(folder)
    try:
        yield {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def timed_rebuild(
    path: Path, out: Path, opts: ReconOptions, tau: float, store: Path | None = None
) -> dict[str, Any]:
    """One rebuild, with the view store in ``store`` (None: off, SIFT extracted)."""
    c0, t0 = cpu_s(), time.perf_counter()
    s = rebuild_recording(path, out, opts, tau, store=None if store is None else ViewStore(store))
    return {**row(s), "wall_s": round(time.perf_counter() - t0, 2), "cpu_s": round(cpu_s() - c0, 2)}


def timed_command(sweep: Path, out: Path, env: dict[str, str], repeats: int) -> list[float]:
    """`dmarl reconstruct --poses known` as a user runs it: a new process each time."""
    cmd = [sys.executable, "-m", "dmarl", "reconstruct", str(sweep), "--poses", "known"]
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        subprocess.run([*cmd, "--out", str(out), "--json"], check=True, capture_output=True, env=env)
        times.append(time.perf_counter() - t0)
    return times


def bench_known(sweep: Path, tmp: Path, tau: float, repeats: int) -> dict[str, Any]:
    """The known-pose rebuild (read, rebuild and score: the whole `dmarl reconstruct`
    but the process start) next to the baseline, medians of ``repeats``."""
    ours = [
        timed_rebuild(sweep, tmp / "known-ours", ReconOptions(poses="known"), tau) for _ in range(repeats)
    ]
    base = [timed_rebuild(sweep, tmp / "known-base", BASELINE, tau) for _ in range(repeats)]
    # the command as a user runs it: a new process (imports, numba's cached kernels loaded)
    with view_store(None) as env:
        command = timed_command(sweep, tmp / "cmd", env, repeats)
    # a second rebuild of the same recording: its pictures' SIFT already in the view store
    store = tmp / "store"
    first = timed_rebuild(sweep, tmp / "known-first", ReconOptions(poses="known"), tau, store)
    warm = []
    for _ in range(repeats):
        warm.append(timed_rebuild(sweep, tmp / "known-warm", ReconOptions(poses="known"), tau, store))
    with view_store(store) as env:
        warm_command = timed_command(sweep, tmp / "cmd-warm", env, repeats)
    # what the store changes is where SIFT comes from: the same arrays, bit for bit; the
    # clouds are compared too (COLMAP on several threads may move a point in either case)
    images = load_pictures(sweep).images
    cold_sift, _ = known.opencv_sift(images, ReconOptions(), None)
    warm_sift, from_store = known.opencv_sift(images, ReconOptions(), ViewStore(store))
    same_sift = from_store == len(images) and all(
        a[0].tobytes() == b[0].tobytes() and a[1].tobytes() == b[1].tobytes()
        for a, b in zip(cold_sift, warm_sift, strict=True)
    )
    same = all(
        (tmp / a / "sweep.ply").read_bytes() == (tmp / "known-ours" / "sweep.ply").read_bytes()
        for a in ("known-first", "known-warm", "cmd", "cmd-warm")
    )

    def med(rows: list[dict[str, Any]], key: str) -> float:
        return round(statistics.median(float(r[key]) for r in rows), 2)

    out = {
        "pictures": ours[0]["pictures"],
        "known_pose_s": med(ours, "wall_s"),
        "known_pose_cpu_s": med(ours, "cpu_s"),
        "known_pose_fscore": ours[0]["fscore"],
        "known_pose_command_s": round(statistics.median(command), 2),
        "known_pose_warm_s": med(warm, "wall_s"),
        "known_pose_warm_cpu_s": med(warm, "cpu_s"),
        "known_pose_warm_command_s": round(statistics.median(warm_command), 2),
        "warm_sift_from_store": warm[0]["sift_from_store"],
        "first_sift_from_store": first["sift_from_store"],
        "same_sift_warm_and_cold": same_sift,
        "same_cloud_warm_and_cold": same,
        "runs_s": {
            "cold": [r["wall_s"] for r in ours],
            "cold_command": [round(t, 2) for t in command],
            "warm": [r["wall_s"] for r in warm],
            "warm_command": [round(t, 2) for t in warm_command],
        },
        "baseline_s": med(base, "wall_s"),
        "baseline_cpu_s": med(base, "cpu_s"),
        "baseline_fscore": base[0]["fscore"],
        "speedup": round(med(base, "wall_s") / med(ours, "wall_s"), 2),
        "ours": ours[0],
        "baseline": base[0],
    }
    log(f"known poses: {json.dumps({k: v for k, v in out.items() if k not in ('ours', 'baseline')})}")
    return out


def bench_choices(sweep: Path, tmp: Path, tau: float) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for label, change in CHOICES:
        r = timed_rebuild(sweep, tmp / "choice", ReconOptions(poses="known", **change), tau)
        out[label] = {k: r[k] for k in ("fscore", "completeness", "precision", "points", "pairs_matched")}
        out[label].update(wall_s=r["wall_s"], cpu_s=r["cpu_s"], cpu_seconds=r["cpu_seconds"])
        log(f"choice {label}: {json.dumps(out[label])}")
    return out


def bench_transitions(cfg: MissionConfig, sweep: Path, tmp: Path, tau: float, n: int) -> dict[str, Any]:
    pics = load_pictures(sweep)
    scene = build_scene(cfg)
    renderer = Renderer(scene, cfg.camera)
    faces = sorted({d.face for d in cfg.drones})
    extra: list[ImageInput] = []
    corners = [(a, b) for i, a in enumerate(faces) for b in faces[i + 1 :] if a[1] != b[1]]
    for a, b in corners:
        for k, pose in enumerate(corner_transition_poses(cfg, scene, a, b, n)):
            name = f"{len(pics.images) + len(extra):04d}_corner_{a[1]}{b[1]}_{k}.png"
            extra.append(ImageInput(name=name, rgb=renderer.render(pose), pose=pose, face="", drone="corner"))
    pics.images = pics.images + extra
    t0 = time.perf_counter()
    res = reconstruct(
        pics.images, pics.intrinsics, tmp / "transitions", ReconOptions(poses="free", dense="off"), store=None
    )
    scored = score_result(pics, res, tau)
    out = {
        "corners": [f"{a}|{b}" for a, b in corners],
        "transition_views_per_corner": n,
        "pictures": res.pictures,
        "registered": res.registered,
        "models": res.models,
        "model_sizes": res.model_sizes,
        "connected": res.connected,
        "center_error": res.center_errors,
        "fscore": scored.get("fscore"),
        "seconds": {k: round(v, 2) for k, v in res.seconds.items()},
        "wall_s": round(time.perf_counter() - t0, 2),
    }
    log(f"free poses + {n} corner views: {json.dumps(out)}")
    return out


def bench_pairing(preset_name: str, tmp: Path, tau: float, seed: int) -> dict[str, Any]:
    cfg = preset(preset_name).replace(seed=seed)
    path = tmp / f"{preset_name}-sweep.mcap"
    fly(cfg, "sweep", path)
    out: dict[str, Any] = {}
    modes: tuple[PairMode, ...] = ("spatial", "exhaustive")
    for mode in modes:
        c0, t0 = cpu_s(), time.perf_counter()
        s = rebuild_recording(
            path, tmp / f"pairs-{mode}", ReconOptions(poses="known", pairs=mode), tau, store=None
        )
        out[mode] = {**row(s), "wall_s": round(time.perf_counter() - t0, 2), "cpu_s": round(cpu_s() - c0, 2)}
        log(f"{preset_name} pairs {mode:10s}: {json.dumps(out[mode])}")
    ex, sp = out["exhaustive"]["seconds"]["match"], out["spatial"]["seconds"]["match"]
    out["match_speedup"] = round(ex / sp, 2) if sp > 0 else None
    ex_c, sp_c = out["exhaustive"]["cpu_seconds"]["match"], out["spatial"]["cpu_seconds"]["match"]
    out["match_cpu_speedup"] = round(ex_c / sp_c, 2) if sp_c > 0 else None
    fs_ex, fs_sp = out["exhaustive"]["fscore"], out["spatial"]["fscore"]
    out["fscore_change"] = None if fs_ex is None or fs_sp is None else round(fs_sp - fs_ex, 4)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper-boxes")
    ap.add_argument("--pairs-preset", default="house", help="preset of the pairing comparison ('' to skip)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tau", type=float, default=0.02)
    ap.add_argument(
        "--transitions", type=int, default=5, help="corner views per pair of adjacent flown faces"
    )
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    ap.add_argument("--keep", type=Path, default=None, help="keep recordings and models in this folder")
    ap.add_argument(
        "--sections",
        default="known,choices,policies,poses,transitions,pairing",
        help="comma-separated sections to run",
    )
    ap.add_argument("--repeats", type=int, default=3, help="known: rebuilds of each (medians)")
    ap.add_argument("--json", action="store_true", help="print only the JSON")
    args = ap.parse_args()
    cfg = preset(args.preset).replace(seed=args.seed)
    results: dict[str, Any] = {
        "preset": args.preset,
        "seed": args.seed,
        "tau_m": args.tau,
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "machine_reference_ms": round(machine_reference_ms(), 1),
    }
    sections = set(args.sections.split(","))
    with tempfile.TemporaryDirectory() as td:
        tmp = args.keep if args.keep is not None else Path(td)
        tmp.mkdir(parents=True, exist_ok=True)
        sweep = tmp / "sweep.mcap"
        if "policies" in sections:
            results["policies"], sweep = bench_policies(cfg, tmp, args.tau)
        elif sections & {"poses", "transitions", "known", "choices"}:
            sweep.unlink(missing_ok=True)
            fly(cfg, "sweep", sweep)
        if "known" in sections:
            results["known"] = bench_known(sweep, tmp, args.tau, args.repeats)
        if "choices" in sections:
            results["choices"] = bench_choices(sweep, tmp, args.tau)
        if "poses" in sections:
            results["poses"] = bench_poses(sweep, tmp, args.tau)
        if "transitions" in sections:
            results["transitions"] = bench_transitions(cfg, sweep, tmp, args.tau, args.transitions)
        if "pairing" in sections and args.pairs_preset:
            results["pairing"] = {
                "preset": args.pairs_preset,
                **bench_pairing(args.pairs_preset, tmp, args.tau, args.seed),
            }
    text = json.dumps(
        results, indent=2, default=lambda o: o.tolist() if isinstance(o, np.ndarray) else str(o)
    )
    if args.out is not None:
        args.out.write_text(text + "\n")
    if args.json or "known" not in results:
        print(text)
        return
    k = results["known"]
    print(
        f"load average {' '.join(str(x) for x in results['load_average'])} (this machine is shared); "
        f"yardstick {results['machine_reference_ms']} ms"
    )
    print(
        f"reconstruct --poses known, {k['pictures']} pictures: {k['known_pose_s']:.2f} s "
        f"(CPU {k['known_pose_cpu_s']:.2f} s), F-score at {args.tau * 100:.0f} cm "
        f"{k['known_pose_fscore']:.4f}; "
        f"baseline {k['baseline_s']:.2f} s (CPU {k['baseline_cpu_s']:.2f} s), F {k['baseline_fscore']:.4f}: "
        f"{k['speedup']}x (target <= 5 s, F >= 0.83); the command as a new process "
        f"{k['known_pose_command_s']:.2f} s"
    )
    print(
        f"second rebuild of the same recording (SIFT of {k['warm_sift_from_store']} of {k['pictures']} "
        f"pictures from the view store): {k['known_pose_warm_s']:.2f} s "
        f"(CPU {k['known_pose_warm_cpu_s']:.2f} s), "
        f"the command {k['known_pose_warm_command_s']:.2f} s; the same SIFT, bit for bit, as extracted: "
        f"{k['same_sift_warm_and_cold']}; the same point cloud, byte for byte, as the cold rebuilds: "
        f"{k['same_cloud_warm_and_cold']} (COLMAP on several threads may move a point either way)"
    )


if __name__ == "__main__":
    main()
