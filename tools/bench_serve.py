"""Benchmark of a split mission on loopback: `dmarl serve`'s decision latency (a picture in,
the drone's next move out) and missions per second, for 1, 4 and 16 simulated agents.

    .venv/bin/python tools/bench_serve.py [--agents 1,4,16] [--missions 3] [--json]

The servers run in this process (a ``Hub`` + gRPC port each, as `dmarl serve` builds them,
recording with fsync as `dmarl serve` does); the agents run as threads of other processes
(``--farm``; spread over ``--agent-procs`` of them, default 4), each flying its simulated
drone through its safety layer, as `dmarl agent` does. A mission has at most 4 drones (one
per face), so N agents fly ceil(N / 4) missions at once, each on its own port. Each
configuration flies one warm-up mission (renders the jitter variants into the view store),
then ``--missions`` measured ones.

- decision latency: from the moment a drone's picture has arrived at the server to the
  moment its next move is sent (the step's novelty checks and rewards in drone order, the
  recorder, the policy; every drone's move of a step is sent at once, so a picture waits
  for the step's other pictures), every move of every measured mission: p50/p95/p99 in ms;
- missions_per_s: measured missions / wall time of the measured missions (the missions of a
  configuration fly at the same time);
- lost_steps: drones lost (Fault link_lost) plus missions that did not complete.
Every socket is 127.0.0.1. The load average is printed with the figures.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from dmarl.config import DroneConfig, MissionConfig, from_dict, preset
from dmarl.features import cv
from dmarl.learning.policies import load_policy
from dmarl.log.mcap_io import RecordingWriter
from dmarl.mission import Mission, recording_metadata
from dmarl.net import grpc_io
from dmarl.net.remote import Hub, NetSink, RemoteMissionEnv

TOKEN = "bench-token-0123456789abcdef"
FACES = ("+x", "+y", "-x", "-y")


def mission_config(n: int, k: int) -> MissionConfig:
    """Mission ``k`` of a configuration: n (<= 4) drones named m{k}_d{i}, one per face."""
    drones = tuple(DroneConfig(name=f"m{k}_d{i}", face=FACES[i]) for i in range(n))
    return preset("paper-boxes").replace(drones=drones, seed=k)


def farm(jobs: list[tuple[int, str]], stop_file: Path) -> None:
    """Agents (threads), one per (port, drone), each joining the next mission on its port
    until ``stop_file`` exists."""
    from dmarl.commands.serve import _agent_link
    from dmarl.net.messages import Command, Reply
    from dmarl.net.protocol import AgentCore

    def agent(port: int, drone: str) -> None:
        cache: dict[str, Any] = {}

        def welcome(cmd: Command) -> AgentCore:
            if "link" not in cache:
                cache["link"] = _agent_link(from_dict(json.loads(cmd.config_json)), drone, None)
            return AgentCore(cache["link"], drone, f"bench/{drone}")

        while not stop_file.exists():
            try:
                grpc_io.run_agent(
                    f"127.0.0.1:{port}",
                    TOKEN,
                    lambda: Reply(op="hello", drone=drone, agent=f"bench/{drone}", kind="sim"),
                    welcome,
                    give_up_s=5.0,
                )
            except Exception:
                time.sleep(0.2)

    threads = [threading.Thread(target=agent, args=job, daemon=True) for job in jobs]
    for t in threads:
        t.start()
    while not stop_file.exists():
        time.sleep(0.2)


def fly_one(
    cfg: MissionConfig, port: int, out: Path, hubs: list[Hub], lock: threading.Lock
) -> dict[str, Any]:
    hub = Hub(cfg, TOKEN, watchdog_s=10.0, reply_timeout_s=5.0, decode_jpeg=cv.decode_jpeg)
    served = grpc_io.serve(hub, f"127.0.0.1:{port}")
    try:
        missing = hub.wait_for_agents(300)
        if missing:
            raise SystemExit(f"bench_serve: no agent for {missing}")
        pol = load_policy("default", cfg, seed=cfg.seed)
        env = RemoteMissionEnv(cfg, hub)
        t = time.perf_counter()
        with RecordingWriter(out, recording_metadata(cfg, pol)) as writer:
            sink = NetSink(writer)
            hub.record_to(sink)
            result = Mission(cfg, pol, sink=sink, env=env).run(1)
        wall = time.perf_counter() - t
    finally:
        hub.finish()
        served.stop(0.5)
    with lock:
        hubs.append(hub)
    lost = sum(f.kind == "link_lost" for f in hub.faults)
    return {"wall_s": wall, "status": result.status, "steps": result.steps, "lost": lost}


def run_config(n_agents: int, missions: int, tmp: Path, procs: int) -> dict[str, Any]:
    k = math.ceil(n_agents / 4)
    sizes = [min(4, n_agents - 4 * i) for i in range(k)]
    ports = [free_port() for _ in range(k)]
    stop = tmp / f"stop-{n_agents}"
    jobs = [f"{ports[k_]}:m{k_}_d{i}" for k_, n in enumerate(sizes) for i in range(n)]
    n_procs = min(len(jobs), procs)
    farms = [
        subprocess.Popen([sys.executable, __file__, "--farm", str(stop), *jobs[j::n_procs]])
        for j in range(n_procs)
    ]
    rows: list[dict[str, Any]] = []
    latencies: list[float] = []
    walls: list[float] = []
    try:
        for m in range(missions + 1):
            hubs: list[Hub] = []
            lock = threading.Lock()
            results: list[dict[str, Any]] = [{} for _ in range(k)]

            def one(
                i: int,
                m: int = m,
                hubs: list[Hub] = hubs,
                lock: threading.Lock = lock,
                results: list[dict[str, Any]] = results,
            ) -> None:
                out = tmp / f"n{n_agents}-m{m}-k{i}.mcap"
                results[i] = fly_one(mission_config(sizes[i], i), ports[i], out, hubs, lock)

            t = time.perf_counter()
            threads = [threading.Thread(target=one, args=(i,)) for i in range(k)]
            for th in threads:
                th.start()
            for th in threads:
                th.join()
            if m == 0:
                continue  # warm-up: the jitter variants are rendered into the view store
            walls.append(time.perf_counter() - t)
            rows.extend(results)
            for h in hubs:
                latencies.extend(h.decision_s)
    finally:
        stop.touch()
        for proc in farms:
            proc.wait(30)
    ms = np.array(latencies) * 1000
    return {
        "agents": n_agents,
        "missions_at_once": k,
        "agent_processes": n_procs,
        "measured_missions": len(rows),
        "decisions": len(latencies),
        "decision_ms_p50": round(float(np.percentile(ms, 50)), 2),
        "decision_ms_p95": round(float(np.percentile(ms, 95)), 2),
        "decision_ms_p99": round(float(np.percentile(ms, 99)), 2),
        "missions_per_s": round(len(rows) / sum(walls), 3),
        "steps": sum(r["steps"] for r in rows),
        "lost_steps": sum(r["lost"] for r in rows) + sum(r["status"] != "completed" for r in rows),
    }


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def main() -> None:
    if len(sys.argv) >= 3 and sys.argv[1] == "--farm":
        jobs = [(int(job.split(":")[0]), job.split(":")[1]) for job in sys.argv[3:]]
        farm(jobs, Path(sys.argv[2]))
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents", default="1,4,16", help="comma-separated agent counts")
    ap.add_argument("--missions", type=int, default=3, help="measured missions per configuration")
    ap.add_argument(
        "--agent-procs", type=int, default=4, help="processes the agents are spread over (threads in each)"
    )
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        rows = [run_config(int(n), args.missions, Path(d), args.agent_procs) for n in args.agents.split(",")]
    report = {"cores": os.cpu_count(), "load_avg": [round(x, 2) for x in os.getloadavg()], "results": rows}
    if args.json:
        print(json.dumps(report, indent=2))
        return
    print(f"cores {report['cores']}, load average {report['load_avg']}")
    for r in rows:
        print(
            f"{r['agents']:>3} agents in {r['agent_processes']} processes ({r['missions_at_once']} missions "
            "at once): decision p50/p95/p99 "
            f"{r['decision_ms_p50']}/{r['decision_ms_p95']}/{r['decision_ms_p99']} ms over {r['decisions']} "
            f"moves, {r['missions_per_s']} missions/s, lost steps {r['lost_steps']} of {r['steps']}"
        )


if __name__ == "__main__":
    main()
