"""Benchmark of replay: events per second with and without picture decoding, the time to
write an .rrd, against the time the mission took to fly.

    .venv/bin/python tools/bench_replay.py [--preset paper-boxes] [--episodes 1] [--policy default]
                                          [--repeats 3] [--json]

Flies the mission into a temporary recording (timing the flight: ``Mission.run`` only, and
the whole of it with the scene set-up), then times, as medians over ``--repeats``:
reading the events; replay = reading + folding them (visit counts, descriptor database
re-checked, returns: ``dmarl replay`` without --verify); replay plus decoding every JPEG;
``dmarl replay --verify`` (re-rendering included); writing the Rerun .rrd. The target: replay
without picture decoding at least 50x faster than the flight.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from dmarl.config import preset
from dmarl.features import cv
from dmarl.learning.policies import load_policy
from dmarl.log import events as ev
from dmarl.log.mcap_io import RecordingWriter, open_recording
from dmarl.mission import Mission, recording_metadata
from dmarl.replay.replayer import replay
from dmarl.viz.rerun_view import write_rrd


def median_time(fn: Callable[[], Any], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper-boxes")
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--policy", default="default")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    cfg = preset(args.preset)
    policy = load_policy(args.policy, cfg, seed=cfg.seed)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        attachments = (
            []
            if policy.checkpoint is None
            else [("policy.safetensors", "application/octet-stream", policy.checkpoint)]
        )
        t0 = time.perf_counter()
        with RecordingWriter(path, recording_metadata(cfg, policy), attachments) as writer:
            result = Mission(cfg, policy, sink=writer).run(args.episodes)
        fly_total = time.perf_counter() - t0
        fly_run = result.wall_s
        rec = open_recording(path)
        n_events = sum(1 for _ in rec.events())
        n_pictures = sum(1 for e in rec.events() if isinstance(e, ev.Capture))

        def read_only() -> None:  # a fresh Recording each time: a small one keeps its events
            for _ in open_recording(path).events():
                pass

        def replay_and_decode() -> None:
            def decode(event: ev.Event, _o: Any, _f: Any) -> None:
                if isinstance(event, ev.Capture):
                    cv.decode_jpeg(event.jpeg)

            replay(open_recording(path), observer=decode)

        t_read = median_time(read_only, args.repeats)
        t_replay = median_time(lambda: replay(open_recording(path)), args.repeats)
        t_decode = median_time(replay_and_decode, args.repeats)
        t_verify = median_time(lambda: replay(open_recording(path), verify=True), 1)
        rrd = Path(tmp) / "bench.rrd"

        def rrd_once() -> None:
            rrd.unlink(missing_ok=True)
            write_rrd(path, rrd)

        t_rrd = median_time(rrd_once, args.repeats)
        out = {
            "preset": args.preset,
            "policy": policy.name,
            "episodes": args.episodes,
            "events": n_events,
            "pictures": n_pictures,
            "recording_bytes": path.stat().st_size,
            "fly_run_s": round(fly_run, 4),
            "fly_total_s": round(fly_total, 4),
            "read_events_per_s": round(n_events / t_read),
            "replay_s": round(t_replay, 4),
            "replay_events_per_s": round(n_events / t_replay),
            "replay_decode_s": round(t_decode, 4),
            "replay_decode_events_per_s": round(n_events / t_decode),
            "verify_s": round(t_verify, 3),
            "rrd_write_s": round(t_rrd, 4),
            "rrd_bytes": rrd.stat().st_size,
            "speedup_replay_vs_fly": round(fly_run / t_replay, 1),
            "speedup_replay_decode_vs_fly": round(fly_run / t_decode, 1),
        }
    if args.json:
        print(json.dumps(out, indent=2))
        return
    print(
        f"{out['preset']} ({out['policy']}, {args.episodes} episode(s)): {n_events} events, "
        f"{n_pictures} pictures, {out['recording_bytes'] / 1024:.0f} KB\n"
        f"  flight: {fly_run:.2f} s (Mission.run), {fly_total:.2f} s with the scene set-up\n"
        f"  read events:             {out['read_events_per_s']:>8} events/s\n"
        f"  replay (fold):           {out['replay_events_per_s']:>8} events/s  {t_replay * 1e3:7.1f} ms  "
        f"{out['speedup_replay_vs_fly']:>6}x faster than the flight (target >= 50x)\n"
        f"  replay + JPEG decoding:  {out['replay_decode_events_per_s']:>8} events/s  "
        f"{t_decode * 1e3:7.1f} ms  {out['speedup_replay_decode_vs_fly']:>6}x\n"
        f"  replay --verify:         {t_verify:.2f} s (re-renders every view)\n"
        f"  .rrd write:              {t_rrd:.2f} s ({out['rrd_bytes'] / 1024:.0f} KB)"
    )


if __name__ == "__main__":
    main()
