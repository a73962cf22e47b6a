"""Benchmark of replay: events per second with and without picture decoding, the time to
write an .rrd, against the time the mission took to fly.

    .venv/bin/python tools/bench_replay.py [--preset paper-boxes] [--episodes 1] [--policy default]
                                          [--repeats 3] [--json]

Flies the mission into a temporary recording with the view store off (a scene's first
flight: every view rendered and described), then again with the store warm (a second
flight of the scene), timing each (``Mission.run`` only, and the whole of it with the scene
set-up); then times, as medians over ``--repeats``: reading the events; replay = reading +
folding them (visit counts, descriptor database re-checked, returns: ``dmarl replay``
without --verify); replay plus decoding every JPEG; ``dmarl replay --verify`` with the views
from the store and with the store off (every view re-rendered); writing the Rerun .rrd.
The target: replay without picture decoding at least 50x faster than the first flight.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from benchlib import machine_reference_ms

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


@contextmanager
def view_store(on: bool) -> Iterator[None]:
    """The view store on (as the environment says) or off (``DMARL_CACHE=off``) inside."""
    saved = os.environ.get("DMARL_CACHE")
    if not on:
        os.environ["DMARL_CACHE"] = "off"
    try:
        yield
    finally:
        if saved is None:
            os.environ.pop("DMARL_CACHE", None)
        else:
            os.environ["DMARL_CACHE"] = saved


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

        def fly(out: Path) -> tuple[float, float]:
            t0 = time.perf_counter()
            with RecordingWriter(out, recording_metadata(cfg, policy), attachments) as writer:
                result = Mission(cfg, policy, sink=writer).run(args.episodes)
            return result.wall_s, time.perf_counter() - t0

        with view_store(False):
            fly_run, fly_total = fly(path)  # the scene's first flight
        fly(Path(tmp) / "fill.mcap")  # fills the store (when it is on)
        warm_run, warm_total = fly(Path(tmp) / "warm.mcap")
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
        t_verify = median_time(lambda: replay(open_recording(path), verify=True), args.repeats)
        with view_store(False):
            t_verify_off = median_time(lambda: replay(open_recording(path), verify=True), 1)
        rrd = Path(tmp) / "bench.rrd"

        def rrd_once() -> None:
            rrd.unlink(missing_ok=True)
            write_rrd(path, rrd)

        t_rrd = median_time(rrd_once, args.repeats)
        out = {
            "preset": args.preset,
            "load_average": [round(x, 2) for x in os.getloadavg()],
            "machine_reference_ms": round(machine_reference_ms(), 1),
            "policy": policy.name,
            "episodes": args.episodes,
            "events": n_events,
            "pictures": n_pictures,
            "recording_bytes": path.stat().st_size,
            "fly_run_s": round(fly_run, 4),
            "fly_total_s": round(fly_total, 4),
            "fly_warm_run_s": round(warm_run, 4),
            "fly_warm_total_s": round(warm_total, 4),
            "read_events_per_s": round(n_events / t_read),
            "replay_s": round(t_replay, 4),
            "replay_events_per_s": round(n_events / t_replay),
            "replay_decode_s": round(t_decode, 4),
            "replay_decode_events_per_s": round(n_events / t_decode),
            "verify_s": round(t_verify, 3),
            "verify_s_no_store": round(t_verify_off, 3),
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
        f"{n_pictures} pictures, {out['recording_bytes'] / 1024:.0f} KB "
        f"(load {out['load_average'][0]}, yardstick {out['machine_reference_ms']} ms)\n"
        f"  first flight (view store off): {fly_run:.2f} s (Mission.run), {fly_total:.2f} s in all\n"
        f"  second flight (store warm):    {warm_run:.2f} s (Mission.run), {warm_total:.2f} s in all\n"
        f"  read events:             {out['read_events_per_s']:>8} events/s\n"
        f"  replay (fold):           {out['replay_events_per_s']:>8} events/s  {t_replay * 1e3:7.1f} ms  "
        f"{out['speedup_replay_vs_fly']:>6}x faster than the first flight (target >= 50x)\n"
        f"  replay + JPEG decoding:  {out['replay_decode_events_per_s']:>8} events/s  "
        f"{t_decode * 1e3:7.1f} ms  {out['speedup_replay_decode_vs_fly']:>6}x\n"
        f"  replay --verify:         {t_verify:.2f} s (views from the store); "
        f"{t_verify_off:.2f} s with the store off (every view re-rendered)\n"
        f"  .rrd write:              {t_rrd:.2f} s ({out['rrd_bytes'] / 1024:.0f} KB)"
    )


if __name__ == "__main__":
    main()
