"""Benchmark of the simulator: `dmarl fly`, training rollouts, evaluation and verification,
each next to its baseline, and the novelty check against cv2.BFMatcher.

    .venv/bin/python tools/bench_fly.py [--preset paper-boxes] [--repeats 5] [--json]

- mission: each run builds a fresh environment (pictures and features come from the view
  store, as in a second `dmarl fly`), flies the sweep policy, timed without the set-up; runs
  with and without recording alternate (medians), and the time spent inside the recorder
  is summed (``recording_share_pct``). Next to it: the same share in missions that render
  every picture (``recording_share_rendering_pct``, the view store off, as every step was
  before the store), and the floor under any recorder on this disk: the time plain os.write
  calls take to write the same bytes, with an fsync after each step, one at the end, or
  none (``recording_floor_*``), as a share of the mission without a recorder plus that time.
- ``warm_steps_per_s``: the simulator steps inside ``train_in_sim`` (time spent in its
  rollouts, after the same run once), next to the same rollouts with every picture scanned
  instead of looked up in the views' match tables; the rewards must be the same.
- ``cold_fly_s``: `dmarl fly` as a new process, second run of the same mission (median of
  --repeats; Python's bytecode cache on, as an installed dmarl runs), next to a run with the
  view store off (``DMARL_CACHE=off``: every picture rendered and described, as before the
  store). The same for `dmarl evaluate --episodes 50`
  and `dmarl replay --verify` of the flown recording. ``verify_vs_cold_fly_no_store``:
  medians of --repeats cold flights (store off) and verifications, run alternately so that
  both see the same spells of the machine's load.
The load average is printed with the figures (the machine is shared), and a fixed Python
loop's time as a yardstick for comparing machines. ``warm_steps_per_s`` is the median of
--repeats runs.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from benchlib import machine_reference_ms

from dmarl.config import preset
from dmarl.env import MissionEnv
from dmarl.features import cv, novelty
from dmarl.features.novelty import DescriptorDatabase
from dmarl.learning.policies import load_policy
from dmarl.log.mcap_io import RecordingWriter
from dmarl.mission import Mission, recording_metadata


class TimedSink:
    """The recorder, with the time spent inside it added up (the direct cost of recording)."""

    def __init__(self, writer: RecordingWriter) -> None:
        self.writer = writer
        self.seconds = 0.0
        self.step_ends: list[int] = []  # the file's size after each step's flush

    def write(self, event: object) -> None:
        t = time.perf_counter()
        self.writer.write(event)  # type: ignore[arg-type]
        self.seconds += time.perf_counter() - t

    def flush_step(self) -> None:
        t = time.perf_counter()
        self.writer.flush_step()
        self.seconds += time.perf_counter() - t
        self.step_ends.append(self.writer.bytes_on_disk)


def fly_once(
    preset_name: str, record: bool, episodes: int, tmp: Path, i: int, keep: list[bytes] | None = None
) -> tuple[float, int, float]:
    """(wall seconds of the mission, drone-steps, seconds spent inside the recorder); with
    ``keep``, the bytes each step added to the recording are appended to it."""
    cfg = preset(preset_name)
    policy = load_policy("sweep", cfg)
    env = MissionEnv(cfg)
    if record:
        path = tmp / f"bench_{i}.mcap"
        with RecordingWriter(path, recording_metadata(cfg, policy)) as writer:
            sink = TimedSink(writer)
            t = time.perf_counter()
            result = Mission(cfg, policy, sink=sink, env=env).run(episodes)
            dt = time.perf_counter() - t
        if keep is not None:
            data = path.read_bytes()
            bounds = [0, *sink.step_ends]
            keep.extend(data[a:b] for a, b in itertools.pairwise(bounds))
        path.unlink()
        return dt, result.steps, sink.seconds
    t = time.perf_counter()
    result = Mission(cfg, policy, sink=None, env=env).run(episodes)
    dt = time.perf_counter() - t
    return dt, result.steps, 0.0


def raw_write_s(parts: list[bytes], tmp: Path, sync_each: bool, sync_end: bool) -> float:
    """Seconds to write ``parts`` to a new file with plain os.write calls: the floor under any
    recorder of the same bytes (no encoding, no compression, no CRC), with an fsync after
    each part (DESIGN.md 3's per-step durability), one at the end, or none."""
    path = tmp / "raw.bin"
    t = time.perf_counter()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        for part in parts:
            view = memoryview(part)
            while view:
                view = view[os.write(fd, view) :]
            if sync_each:
                os.fsync(fd)
        if sync_end and not sync_each:
            os.fsync(fd)
    finally:
        os.close(fd)
    dt = time.perf_counter() - t
    path.unlink()
    return dt


def recording_floor(parts: list[bytes], tmp: Path, mission_s: float, repeats: int) -> dict[str, float]:
    """The share of a mission that only writing its recording's bytes would take (the
    mission's time without a recorder plus the write's), per way of syncing; medians."""
    out: dict[str, float] = {}
    ways = (("step_fsync", True, False), ("one_fsync", False, True), ("no_fsync", False, False))
    for name, each, end in ways:
        s = statistics.median(raw_write_s(parts, tmp, each, end) for _ in range(max(3, 3 * repeats)))
        out[f"recording_floor_{name}_ms"] = round(1000 * s, 2)
        out[f"recording_floor_{name}_pct"] = round(100 * s / (mission_s + s), 2)
    return out


def rendering_share(preset_name: str, episodes: int, tmp: Path, repeats: int) -> float:
    """``recording_share_pct`` of missions that render and describe every picture (the view
    store off, a fresh environment each), as every step did before the store; median."""
    saved = os.environ.get("DMARL_CACHE")
    os.environ["DMARL_CACHE"] = "off"
    try:
        shares = []
        for i in range(repeats):
            dt, _, rec_s = fly_once(preset_name, True, episodes, tmp, 1000 + i)
            shares.append(rec_s / dt)
    finally:
        if saved is None:
            del os.environ["DMARL_CACHE"]
        else:
            os.environ["DMARL_CACHE"] = saved
    return round(100 * statistics.median(shares), 2)


def warm_training(preset_name: str, updates: int, lookup: bool) -> tuple[float, int, list[float]]:
    """(seconds inside the rollouts, drone-steps, return curve) of ``updates`` updates, after
    the same run once (every view and match table then in memory, as in a long training);
    ``lookup`` False scans every picture instead of the match tables."""
    import dataclasses

    import dmarl.learning.simtrain as st
    from dmarl.learning import rollouts

    cfg = preset(preset_name)
    pinned = cfg.replace(scene=dataclasses.replace(cfg.scene, seed=cfg.scene_seed))
    rollouts._ENVS.clear()
    env = rollouts.environment(rollouts.SIM, pinned)  # the environment the rollouts will use
    views = env.links[cfg.agents[0]].views
    for d in cfg.drones:  # every view rendered and described: the store's state on a second run
        for r in range(cfg.grid.rows):
            for c in range(cfg.grid.cols):
                for v in range(cfg.scene.jitter_variants):
                    views.get(d.face, (r, c), v)
                    views.shot(d.face, (r, c), v)
    if not lookup:
        env.views, env._indexed = None, set()
    spent = [0.0, 0]
    inner = st.fly_update

    def timed(*a, **k):  # type: ignore[no-untyped-def]
        t = time.perf_counter()
        eps = inner(*a, **k)
        spent[0] += time.perf_counter() - t
        spent[1] += sum(sum(e.lengths.values()) for e in eps)
        return eps

    st.fly_update = timed  # type: ignore[assignment]
    try:
        st.train_in_sim(cfg, st.SimTrainConfig(updates=updates))  # the same run once: tables ready
        spent[:] = [0.0, 0]
        result = st.train_in_sim(cfg, st.SimTrainConfig(updates=updates))
    finally:
        st.fly_update = inner  # type: ignore[assignment]
        rollouts._ENVS.clear()
    return float(spent[0]), int(spent[1]), list(result.curves.return_mean)


def command_env() -> dict[str, str]:
    """The environment of the timed commands: this one, with Python's bytecode cache on
    (PYTHONDONTWRITEBYTECODE dropped), as an installed dmarl runs; without it every command
    compiles dmarl's modules from source again (about 0.25 s on the project's machines)."""
    return {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


def command_s(args: list[str], env: dict[str, str] | None = None) -> float:
    """Wall seconds of one `dmarl` command as a new process."""
    t = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "dmarl", *args], check=True, capture_output=True, env=env or command_env()
    )
    return time.perf_counter() - t


def commands(preset_name: str, repeats: int, tmp: Path) -> dict[str, float]:
    """Cold-process times of fly (second run), evaluate and replay --verify, and their
    baselines with the view store off."""
    off = {**command_env(), "DMARL_CACHE": "off"}
    fly = ["fly", "--preset", preset_name, "--json"]
    rec = tmp / "cold_0.mcap"
    command_s([*fly, "--out", str(tmp / "first.mcap")])  # fills the view store
    cold = [command_s([*fly, "--out", str(tmp / f"cold_{i}.mcap")]) for i in range(repeats)]
    ev = ["evaluate", "--preset", preset_name, "--episodes", "50", "--json", "--heatmap", str(tmp / "h.png")]
    command_s(ev)
    evaluate = [command_s(ev) for _ in range(repeats)]
    evaluate_off = command_s(ev, off)
    # verify and the cold flight it is compared with alternate, so that both medians see the
    # same spells of the shared machine's load (it moves 2x within minutes)
    verify, cold_off = [], []
    for i in range(repeats):
        cold_off.append(command_s([*fly, "--out", str(tmp / f"off_{i}.mcap")], off))
        verify.append(command_s(["replay", str(rec), "--verify", "--json"]))
    verify_off = command_s(["replay", str(rec), "--verify", "--json"], off)
    return {
        "cold_fly_s": round(statistics.median(cold), 3),
        "cold_fly_s_no_store": round(statistics.median(cold_off), 3),
        "evaluate_50_s": round(statistics.median(evaluate), 3),
        "evaluate_50_s_no_store": round(evaluate_off, 3),
        "verify_s": round(statistics.median(verify), 3),
        "verify_s_no_store": round(verify_off, 3),
        "verify_vs_cold_fly_no_store": round(statistics.median(cold_off) / statistics.median(verify), 1),
    }


def realistic_descriptors(n: int, rng: np.random.Generator) -> np.ndarray:
    """ORB descriptors of rendered pictures of the simulated scene, topped up with random
    ones (a real database mixes near-duplicates and unrelated descriptors)."""
    from dmarl.world.render import ViewCache
    from dmarl.world.scene import build_scene

    cfg = preset("paper-boxes")
    views = ViewCache(cfg, build_scene(cfg))
    out = []
    for face in ("+x", "+y"):
        for r in range(3):
            for c in range(3):
                img, _ = views.get(face, (r, c), 0)
                out.append(cv.extract_orb(img, 500)[1])
    real = np.concatenate(out)
    extra = rng.integers(0, 256, size=(max(0, n - len(real)), 32), dtype=np.uint8)
    return np.concatenate([real, extra])[:n]


def bench_novelty(
    db_size: int, query: np.ndarray, data: np.ndarray, threshold: int, repeats: int
) -> tuple[float, float, bool, float, bool]:
    """(ms of is_new, ms of BFMatcher, exact, ms of the first is_new, which builds the
    multi-index, whether the database answered from a multi-index or scanned: its plan
    follows the index's probe price measured in this process): medians of ``repeats``
    after the first."""
    db = DescriptorDatabase(threshold)
    db.add(data[:db_size])
    t = time.perf_counter()
    first = db.is_new(query)
    first_ms = 1000 * (time.perf_counter() - t)
    ours, theirs = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        mask = db.is_new(query)
        ours.append(time.perf_counter() - t)
        t = time.perf_counter()
        dmin = cv.bf_min_distances(query, data[:db_size])
        theirs.append(time.perf_counter() - t)
    exact = bool(np.array_equal(mask, dmin > threshold) and np.array_equal(first, mask))
    indexed = bool(db._indexes)
    return 1000 * statistics.median(ours), 1000 * statistics.median(theirs), exact, first_ms, indexed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="paper-boxes")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--updates", type=int, default=5, help="training updates timed")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    load = os.getloadavg()
    rec_t, norec_t, inside = [], [], []
    steps = 0
    parts: list[bytes] = []
    with tempfile.TemporaryDirectory() as d:
        for i in range(args.repeats):
            dt, steps, _ = fly_once(args.preset, False, args.episodes, Path(d), i)
            norec_t.append(dt)
            dt, steps, rec_s = fly_once(args.preset, True, args.episodes, Path(d), i, None if i else parts)
            rec_t.append(dt)
            inside.append(rec_s / dt)
        floor = recording_floor(parts, Path(d), statistics.median(norec_t), args.repeats)
        share_rendering = rendering_share(args.preset, args.episodes, Path(d), min(3, args.repeats))
        cmd = commands(args.preset, args.repeats, Path(d))
    warm = [warm_training(args.preset, args.updates, lookup=True) for _ in range(args.repeats)]
    warm_rates = [n / s for s, n, _ in warm]
    _, warm_steps, warm_returns = warm[0]
    scan_s, scan_steps, scan_returns = warm_training(args.preset, args.updates, lookup=False)
    sps = steps / statistics.median(rec_t)
    sps_no = steps / statistics.median(norec_t)

    rng = np.random.default_rng(0)
    threshold = preset(args.preset).reward.hamming_threshold
    data = realistic_descriptors(100_000, rng)
    # a new picture's descriptors: half near-duplicates of stored ones, half unrelated
    near = data[rng.integers(0, 9000, 250)].copy()
    flips = rng.integers(0, 256, size=(250, 20))
    for row, bits in enumerate(flips):
        for b in bits:
            near[row, b // 8] ^= np.uint8(1 << (b % 8))
    query = np.concatenate([near, rng.integers(0, 256, size=(250, 32), dtype=np.uint8)])
    bench_novelty(10_000, query, data, threshold, 1)  # compiles (or loads) the index's kernels
    n10, b10, e10, f10, _ = bench_novelty(10_000, query, data, threshold, 7)
    n100, b100, e100, f100, indexed100 = bench_novelty(100_000, query, data, threshold, 7)
    costs = novelty.machine_costs(DescriptorDatabase(threshold).backend, threshold)

    out = {
        "preset": args.preset,
        "load_average": [round(x, 2) for x in load],
        "machine_reference_ms": round(machine_reference_ms(), 1),
        "bytecode_cache": "on",
        "warm_steps_per_s": round(statistics.median(warm_rates), 1),
        "warm_steps_per_s_range": [round(min(warm_rates), 1), round(max(warm_rates), 1)],
        "warm_steps_per_s_scan": round(scan_steps / scan_s, 1),
        "warm_drone_steps": warm_steps,
        "warm_same_rewards": warm_returns == scan_returns
        and warm_steps == scan_steps
        and all(r == warm_returns and n == warm_steps for _, n, r in warm),
        **cmd,
        "drone_steps": steps,
        "steps_per_s": round(sps, 2),
        "steps_per_s_no_record": round(sps_no, 2),
        "recording_overhead_pct": round(100 * (statistics.median(rec_t) / statistics.median(norec_t) - 1), 2),
        "recording_share_pct": round(100 * statistics.median(inside), 2),
        "recording_share_rendering_pct": share_rendering,
        "recording_bytes": sum(map(len, parts)),
        **floor,
        "novelty_ms_10k": round(n10, 2),
        "bfmatcher_ms_10k": round(b10, 2),
        "novelty_ms_100k": round(n100, 2),
        "bfmatcher_ms_100k": round(b100, 2),
        "speedup_100k": round(b100 / n100, 2),
        "novelty_first_ms_10k": round(f10, 2),
        "novelty_first_ms_100k": round(f100, 2),
        "novelty_exact": e10 and e100,
        "novelty_indexed_100k": indexed100,
        "novelty_probe_ns": round(costs.probe_ns, 2),
        "novelty_scan_row_ns": round(costs.scan_row_ns, 3),
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return
    print(
        f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} (this machine is shared); "
        f"machine yardstick sum(range(10**6)) {out['machine_reference_ms']:.1f} ms; "
        "commands run with the bytecode cache on"
    )
    lo, hi = out["warm_steps_per_s_range"]
    print(
        f"training rollouts {args.preset}: {out['warm_steps_per_s']:.0f} drone-steps/s, median of "
        f"{args.repeats} ({lo:.0f}-{hi:.0f}) "
        f"(every picture scanned instead: {out['warm_steps_per_s_scan']:.0f}/s; "
        f"{warm_steps} drone-steps, same rewards: {out['warm_same_rewards']}; target >= 2000)"
    )
    print(
        f"dmarl fly, new process, second run: {out['cold_fly_s']:.2f} s "
        f"(view store off: {out['cold_fly_s_no_store']:.2f} s; target <= 1.5 s)"
    )
    print(
        f"dmarl evaluate --episodes 50: {out['evaluate_50_s']:.2f} s "
        f"(view store off: {out['evaluate_50_s_no_store']:.2f} s; target <= 2 s)"
    )
    print(
        f"dmarl replay --verify: {out['verify_s']:.2f} s (view store off: {out['verify_s_no_store']:.2f} s); "
        f"{out['verify_vs_cold_fly_no_store']}x faster than flying it cold (target >= 10x)"
    )
    print(f"mission {args.preset}: {steps} drone-steps per run, median of {args.repeats} runs each")
    print(f"  with recording    {out['steps_per_s']:8.2f} drone-steps/s")
    print(f"  without recording {out['steps_per_s_no_record']:8.2f} drone-steps/s")
    print(f"  recording overhead {out['recording_overhead_pct']:+.2f} % (wall-clock difference, noisy)")
    print(f"  time inside the recorder {out['recording_share_pct']:.2f} % of the mission (target <= 3 %)")
    print(
        f"  the same with every picture rendered (view store off, as before the store):"
        f" {out['recording_share_rendering_pct']:.2f} %"
    )
    print(
        f"  floor: only writing the recording's {out['recording_bytes'] / 1e6:.2f} MB with os.write"
        f" would take {out['recording_floor_step_fsync_pct']:.2f} % with an fsync a step"
        f" ({out['recording_floor_step_fsync_ms']:.2f} ms), {out['recording_floor_one_fsync_pct']:.2f} % with"
        f" one ({out['recording_floor_one_fsync_ms']:.2f} ms), {out['recording_floor_no_fsync_pct']:.2f} %"
        f" with none ({out['recording_floor_no_fsync_ms']:.2f} ms)"
    )
    print(
        f"novelty check, 500 descriptors per picture (threshold {threshold}), exact: {out['novelty_exact']}"
    )
    print(
        f"  db 10k : dmarl {n10:7.2f} ms   cv2.BFMatcher {b10:7.2f} ms   ({b10 / n10:.1f}x)"
        f"   first query, building the multi-index: {f10:.0f} ms"
    )
    print(
        f"  db 100k: dmarl {n100:7.2f} ms   cv2.BFMatcher {b100:7.2f} ms   ({b100 / n100:.1f}x,"
        f" target >= 20x)   first query, building the multi-index: {f100:.0f} ms"
    )
    how = "the multi-index" if indexed100 else "a scan"
    print(
        f"  at 100k the database answered from {how}: its plan follows the prices measured in this"
        f" process (index probe {out['novelty_probe_ns']:.1f} ns, scanned row"
        f" {out['novelty_scan_row_ns']:.2f} ns)"
    )


if __name__ == "__main__":
    main()
