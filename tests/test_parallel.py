"""Engines: the same results in this process, in worker processes and on a local Ray instance."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from pathlib import Path

import pytest

from dmarl.config import preset
from dmarl.errors import ConfigError
from dmarl.learning.evaluate import evaluate
from dmarl.parallel import check_engine, ray_shutdown, run_tasks


@pytest.fixture(scope="module")
def ray_instance() -> Iterator[None]:
    yield
    ray_shutdown()


def test_run_tasks_keeps_the_order_on_every_engine(ray_instance: None) -> None:
    want = [math.factorial(i) for i in range(7)]  # a function every worker can import
    done: list[tuple[int, int]] = []
    assert run_tasks(math.factorial, list(range(7)), "process", 1, lambda d, n: done.append((d, n))) == want
    assert done[-1] == (7, 7)
    assert run_tasks(math.factorial, list(range(7)), "process", 2) == want
    assert run_tasks(math.factorial, list(range(7)), "ray", 2) == want


def test_evaluation_is_the_same_on_ray_as_in_this_process(ray_instance: None) -> None:
    cfg = preset("tiny")
    here = evaluate(cfg, "random", None, 3, seed=4).to_dict()
    on_ray = evaluate(cfg, "random", None, 3, seed=4, engine="ray", workers=2).to_dict()
    assert here == on_ray


@pytest.mark.parametrize(("engine", "workers"), [("spark", 1), ("process", 0)])
def test_bad_engines_are_refused(engine: str, workers: int) -> None:
    with pytest.raises(ConfigError):
        check_engine(engine, workers)


def test_training_is_the_same_on_ray_as_in_this_process(ray_instance: None) -> None:
    import torch

    from dmarl.learning.reinforce import ReinforceConfig
    from dmarl.learning.simtrain import SimTrainConfig, train_in_sim

    cfg = preset("tiny")
    tc = SimTrainConfig(updates=2, reinforce=ReinforceConfig(lr=0.05, batch_episodes=4), seed=5)
    here = train_in_sim(cfg, tc)
    on_ray = train_in_sim(cfg, tc, engine="ray", workers=2)
    assert here.curves.to_dict() == on_ray.curves.to_dict()
    assert all(torch.equal(p, q) for p, q in zip(here.net.parameters(), on_ray.net.parameters(), strict=True))


def test_a_tasks_own_error_comes_back_as_its_one_line_on_ray(ray_instance: None) -> None:
    """Not as Ray's wrapper, whose text is the worker's whole traceback (the CLI printed it)."""
    with pytest.raises(ConfigError, match="unknown preset 'castle'") as info:
        run_tasks(preset, ["tiny", "castle", "nowhere"], "ray", 2)
    assert type(info.value) is ConfigError and "Traceback" not in str(info.value)


def test_a_huge_worker_count_starts_a_local_ray_instance_no_larger_than_the_cpus(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # `--engine ray --workers 10**20` ended in Ray's "Resource quantities must be at most 1e14"
    # traceback (10**10: a start-up time-out), whatever the number of tasks; a first call of
    # few tasks still starts as many CPUs as the machine has (the instance serves later calls)
    from dmarl import parallel

    monkeypatch.setattr(parallel, "usable_cpus", lambda: 2)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)

    asked: list[int] = []

    def ray_init(workers: int) -> None:
        asked.append(workers)
        raise ConfigError("stop here")

    monkeypatch.setattr(parallel, "ray_init", ray_init)
    for workers, tasks, want in ((10**20, 3, 2), (2, 3, 2), (10**20, 1, 2), (1, 1, 1), (8, 5, 2)):
        with pytest.raises(ConfigError, match="stop here"):
            run_tasks(math.factorial, list(range(1, tasks + 1)), "ray", workers)
        assert asked.pop() == want


def test_the_process_engine_starts_no_more_workers_than_the_cpus(monkeypatch: pytest.MonkeyPatch) -> None:
    # --workers 32 on two cores started 32 spawned workers: 10.8 s against 0.67 s with one, for
    # the same results
    from dmarl import parallel

    sized: list[int] = []
    real_pool = parallel._pool

    def pool(workers: int):  # type: ignore[no-untyped-def]
        sized.append(workers)
        return real_pool(workers)

    monkeypatch.setattr(parallel, "_pool", pool)
    monkeypatch.setattr(parallel, "usable_cpus", lambda: 2)
    assert run_tasks(math.factorial, list(range(6)), "process", 32) == [math.factorial(i) for i in range(6)]
    assert sized == [2]
    monkeypatch.setattr(parallel, "usable_cpus", lambda: 1)
    assert run_tasks(math.factorial, list(range(6)), "process", 32) == [math.factorial(i) for i in range(6)]
    assert sized == [2]  # one CPU: in this process, no pool


def test_more_worker_processes_than_the_memory_holds_are_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    # --workers 10**5 started a spawned process for every episode, each 150 MB or more, until
    # the machine ran out of memory (a local Ray instance as well: a worker a CPU); on a
    # machine of many CPUs the bound still holds
    from dmarl import parallel
    from dmarl.commands import common

    monkeypatch.setattr(parallel, "usable_cpus", lambda: 10**6)
    monkeypatch.setattr(common, "available_memory_bytes", lambda: 2 << 30)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    for engine in ("process", "ray"):
        with pytest.raises(
            ConfigError, match=r"--workers 100000 would start 100000 worker processes"
        ) as info:
            common.check_workers_fit(engine, 10**5, 10**6)
        assert "use fewer --workers (this machine has 1000000 CPUs)" in str(info.value)
    common.check_workers_fit("process", 10**5, 8)  # 8 tasks start 8 workers: they fit
    monkeypatch.setenv("RAY_ADDRESS", "auto")
    common.check_workers_fit("ray", 10**5, 10**6)  # a cluster sizes its own


def test_a_ray_address_that_takes_no_connection_is_refused_at_once() -> None:
    import socket

    from dmarl import parallel

    with socket.socket() as s:  # a loopback port that was free a moment ago: closed
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    for address in (f"127.0.0.1:{port}", f"ray://127.0.0.1:{port}"):
        with pytest.raises(ConfigError, match="no Ray cluster answers at RAY_ADDRESS"):
            parallel._check_reachable(address)
    parallel._check_reachable("auto")  # Ray's to resolve


def test_a_worker_stopped_by_ctrl_c_ends_without_a_traceback(tmp_path: Path) -> None:
    """Ctrl-C at a terminal reaches every process of the group: the workers end quietly and
    the command alone says "interrupted" (evaluate --workers 2 printed 36-47 lines)."""
    import subprocess
    import sys

    script = tmp_path / "stop.py"
    script.write_text(
        "import multiprocessing, os, signal, time\n"
        "from concurrent.futures import ProcessPoolExecutor\n"
        "from dmarl.parallel import quiet_worker\n"
        "def task(_):\n"
        "    os.kill(os.getpid(), signal.SIGINT)\n"
        "    time.sleep(30)\n"
        "if __name__ == '__main__':\n"
        "    ctx = multiprocessing.get_context('spawn')\n"
        "    with ProcessPoolExecutor(1, mp_context=ctx, initializer=quiet_worker) as pool:\n"
        "        try:\n"
        "            pool.submit(task, 0).result(timeout=120)\n"
        "        except Exception as e:\n"
        "            print(type(e).__name__)\n"
    )
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert out.stdout.strip() == "BrokenProcessPool", out.stderr
    assert "Traceback" not in out.stderr and "KeyboardInterrupt" not in out.stderr


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie nobody reaped counts as ended)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rpartition(")")[2].split()[0] != "Z"


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads processes from /proc (Linux)")
@pytest.mark.parametrize("death_signal", [True, False], ids=["kernel", "watch-thread"])
def test_workers_end_with_a_command_killed_outright(tmp_path: Path, death_signal: bool) -> None:
    """A command killed with SIGKILL left its workers running, then blocked on the pool's
    queue for good; they now end with it: by the watch thread, and by the kernel's death
    signal where the pool asks for it (tested on workers that hold the GIL, which the watch
    thread alone could not end)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    script = tmp_path / "killed.py"
    script.write_text(
        "import multiprocessing, sys, time\n"
        "from concurrent.futures import ProcessPoolExecutor\n"
        "from dmarl.parallel import quiet_worker\n"
        "def task(path, hold):\n"
        "    open(path, 'w').close()\n"
        "    if hold:  # as a long native call holding the GIL: the watch thread cannot run\n"
        "        sys.setswitchinterval(1e6)\n"
        "        while True:\n"
        "            pass\n"
        "    time.sleep(120)\n"
        "if __name__ == '__main__':\n"
        "    ctx = multiprocessing.get_context('spawn')\n"
        "    flag = sys.argv[1] == 'True'\n"
        "    pool = ProcessPoolExecutor(2, mp_context=ctx, initializer=quiet_worker, initargs=(flag,))\n"
        "    futures = [pool.submit(task, f'{sys.argv[2]}/{i}', flag) for i in range(2)]\n"
        "    print(' '.join(str(p) for p in sorted(pool._processes)), flush=True)\n"
        "    time.sleep(120)\n"
    )
    workers: list[int] = []
    args = [sys.executable, str(script), str(death_signal), str(tmp_path)]
    with subprocess.Popen(args, stdout=subprocess.PIPE, text=True) as proc:
        try:
            assert proc.stdout is not None
            line = proc.stdout.readline()
            workers = [int(p) for p in line.split()]
            deadline = time.monotonic() + 120
            while not all((tmp_path / str(i)).exists() for i in range(2)) and time.monotonic() < deadline:
                time.sleep(0.1)  # until both workers run their task
            assert len(workers) == 2 and all(_alive(p) for p in workers), line
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
            deadline = time.monotonic() + 20
            while any(_alive(p) for p in workers) and time.monotonic() < deadline:
                time.sleep(0.1)
            assert not any(_alive(p) for p in workers), "workers outlived the killed command"
        finally:
            proc.kill()
            for p in workers:
                with contextlib.suppress(OSError):
                    os.kill(p, signal.SIGKILL)


def _recording(path: Path) -> tuple[dict[str, str], list[tuple[object, ...]], list[object]]:
    """What a recording holds, but the wall clock it was written at: its metadata (less
    ``created_utc``), its attachments and its events."""
    from dmarl.log.reader import open_recording

    rec = open_recording(path)
    meta = {k: v for k, v in rec.metadata.items() if k != "created_utc"}
    return meta, [tuple(a) for a in rec.attachments], list(rec.events())


def test_recorded_training_rollouts_are_the_same_on_every_engine(
    ray_instance: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A rollout flown in a worker is recorded as in this process: the same events, the same
    metadata and the checkpoint that flew it attached (without it `replay --verify` refuses
    the recording), whichever engine and worker count flew it."""
    import dmarl.parallel
    from dmarl.learning.reinforce import ReinforceConfig
    from dmarl.learning.simtrain import SimTrainConfig, train_in_sim

    monkeypatch.setattr(dmarl.parallel, "usable_cpus", lambda: 2)  # two workers even on one CPU
    cfg = preset("tiny")
    tc = SimTrainConfig(updates=2, reinforce=ReinforceConfig(lr=0.05, batch_episodes=4), seed=6)
    runs = {"here": ("process", 1), "processes": ("process", 2), "ray": ("ray", 2)}
    for name, (engine, workers) in runs.items():
        folder = tmp_path / name
        train_in_sim(
            cfg, tc, engine=engine, workers=workers, record=lambda u, i, f=folder: str(f / f"u{u}_{i}.mcap")
        )
    names = sorted(p.name for p in (tmp_path / "here").iterdir())
    assert names == ["u0_0.mcap", "u0_1.mcap", "u1_0.mcap", "u1_1.mcap"]
    for name in names:
        want = _recording(tmp_path / "here" / name)
        assert len(want[1]) == 1 and want[1][0][0] == "policy.safetensors", want[1]  # the checkpoint
        for other in ("processes", "ray"):
            assert _recording(tmp_path / other / name) == want, (other, name)
