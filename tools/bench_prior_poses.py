"""Benchmark of rebuilding from commanded poses (``reconstruct --poses prior``).

A real drone logs where it was sent, not where it was. The ``paper-boxes-real`` preset
simulates that: every picture is rendered from a jittered true pose (3 cm, 1 degree per
axis) while the logged pose is the commanded viewpoint. One sweep of every cell is flown
on ``paper-boxes`` and on ``paper-boxes-real`` (same seed), recorded through the real writer
and reader, and rebuilt five ways:

1. ``paper-boxes, known (true)``: the simulator's logged poses are the true ones;
2. ``real, true poses as known``: paper-boxes-real's pictures with their true poses
   (recomputed from config + variant) put in place of the logged ones: the best a rebuild of
   these pictures can do, the target's reference;
3. ``real, commanded as known``: trusting the commanded poses (``--poses known``);
4. ``real, prior (auto)``: the default, which picks ``prior`` for this recording;
5. ``real, free``: incremental SfM aligned to the logged (commanded) centres only.

Each row: camera position / rotation error against the simulator's truth (mean, median),
F-score, completeness and precision at ``--tau``, CPU seconds of the rebuild. Run:
``.venv/bin/python tools/bench_prior_poses.py [--json] [--out FILE]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from dmarl.config import MissionConfig, preset
from dmarl.learning.policies import load_policy
from dmarl.log.mcap_io import RecordingWriter
from dmarl.mission import Mission, recording_metadata
from dmarl.recon import truth
from dmarl.recon.data import ReconOptions
from dmarl.recon.pipeline import reconstruct
from dmarl.recon.recording import load_pictures, rebuild_recording, score_result


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def fly(cfg: MissionConfig, path: Path) -> None:
    pol = load_policy("sweep", cfg, seed=cfg.seed)
    with RecordingWriter(path, recording_metadata(cfg, pol)) as writer:
        Mission(cfg, pol, sink=writer).run(1)


def row(s: dict[str, Any], cpu: float, wall: float) -> dict[str, Any]:
    pe = s.get("pose_error") or {}
    return {
        "poses": s["poses"],
        "pairs": s["pairs"],
        "pictures": s["pictures"],
        "registered": s["registered"],
        "models": s["models"],
        "position_mean_m": pe.get("position_mean_m"),
        "position_median_m": pe.get("position_median_m"),
        "rotation_mean_deg": pe.get("rotation_mean_deg"),
        "rotation_median_deg": pe.get("rotation_median_deg"),
        "fscore": s.get("fscore"),
        "completeness": s.get("completeness"),
        "precision": s.get("precision"),
        "logged_pose_error": s.get("logged_pose_error"),
        "cpu_s": round(cpu, 2),
        "wall_s": round(wall, 2),
    }


def rebuild(path: Path, out: Path, opts: ReconOptions, tau: float) -> dict[str, Any]:
    c0, t0 = cpu_s(), time.perf_counter()
    s = rebuild_recording(path, out, opts, tau, store=None)  # SIFT extracted in every row
    return row(s, cpu_s() - c0, time.perf_counter() - t0)


def rebuild_with_true_poses(path: Path, out: Path, tau: float) -> dict[str, Any]:
    """The recording's pictures with their true poses in place of the logged ones."""
    c0, t0 = cpu_s(), time.perf_counter()
    pics = load_pictures(path)
    assert pics.config is not None
    true = truth.true_poses(pics.config, pics.images)
    pics.images = [
        dataclasses.replace(im, pose=p, pose_is_prior=False) for im, p in zip(pics.images, true, strict=True)
    ]
    res = reconstruct(pics.images, pics.intrinsics, out, ReconOptions(poses="known"), store=None)
    s = {**res.summary(), **score_result(pics, res, tau)}
    return row(s, cpu_s() - c0, time.perf_counter() - t0)


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tau", type=float, default=0.02)
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    ap.add_argument("--json", action="store_true", help="print the JSON instead of the table")
    args = ap.parse_args()
    results: dict[str, Any] = {
        "seed": args.seed,
        "tau_m": args.tau,
        "cores": os.cpu_count(),
        "load_average_start": [round(x, 2) for x in os.getloadavg()],
        "rows": {},
    }
    rows: dict[str, Any] = results["rows"]
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        boxes, real = tmp / "boxes.mcap", tmp / "real.mcap"
        fly(preset("paper-boxes").replace(seed=args.seed), boxes)
        fly(preset("paper-boxes-real").replace(seed=args.seed), real)
        runs: tuple[tuple[str, Callable[[], dict[str, Any]]], ...] = (
            ("paper-boxes, known (true)", lambda: rebuild(boxes, tmp / "m1", ReconOptions(), args.tau)),
            ("real, true poses as known", lambda: rebuild_with_true_poses(real, tmp / "m2", args.tau)),
            (
                "real, commanded as known",
                lambda: rebuild(real, tmp / "m3", ReconOptions(poses="known"), args.tau),
            ),
            ("real, prior (auto)", lambda: rebuild(real, tmp / "m4", ReconOptions(), args.tau)),
            ("real, free", lambda: rebuild(real, tmp / "m5", ReconOptions(poses="free"), args.tau)),
        )
        for label, run in runs:
            rows[label] = run()
            log(f"{label}: {json.dumps(rows[label])}")
    results["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    ref, got = rows["real, true poses as known"]["fscore"], rows["real, prior (auto)"]["fscore"]
    results["prior_fscore_gap"] = None if ref is None or got is None else round(ref - got, 4)
    text = json.dumps(results, indent=2)
    if args.out is not None:
        args.out.write_text(text + "\n")
    if args.json:
        print(text)
        return
    print(f"tau {args.tau * 100:g} cm, seed {args.seed}, load average {results['load_average_start']}")
    print(
        "| rebuild | poses | position mean / median | rotation mean / median | F | compl. | prec. | CPU s |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for label, r in rows.items():
        print(
            f"| {label} | {r['poses']} "
            f"| {r['position_mean_m'] * 1000:.1f} / {r['position_median_m'] * 1000:.1f} mm "
            f"| {r['rotation_mean_deg']:.3f} / {r['rotation_median_deg']:.3f} deg | {r['fscore']:.3f} "
            f"| {r['completeness']:.3f} | {r['precision']:.3f} | {r['cpu_s']:.1f} |"
        )
    print(
        f"prior-refined F-score gap to the true-pose rebuild: {results['prior_fscore_gap']} (target <= 0.05)"
    )


if __name__ == "__main__":
    main()
