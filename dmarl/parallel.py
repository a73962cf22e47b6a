"""Parallel engines: run one top-level function over a list of tasks, in order, in this
process, in local worker processes, or on Ray.

``run_tasks(fn, tasks, engine, workers)`` returns ``[fn(t) for t in tasks]`` whichever
engine runs them, so a caller's results never depend on the engine or the worker count (as
long as ``fn`` is a pure function of its task, which is how rollouts and rebuilds are
written: every task carries its own seed). ``fn`` and the tasks must be picklable; ``fn``
may keep per-process caches in module globals (a worker process, local or Ray's, runs many
tasks).

- ``process`` with ``workers == 1``: in this process (the default everywhere).
- ``process`` with ``workers > 1``: a ``ProcessPoolExecutor`` with the ``spawn`` start
  method (no fork of torch or faiss state), kept for the life of the process, of at most as
  many workers as this process has CPUs (``local_workers``).
- ``ray``: Ray tasks. ``ray.init`` joins the cluster named by ``RAY_ADDRESS`` when it is
  set (``RAY_ADDRESS=auto`` for the cluster this machine belongs to, or ``ray://HOST:10001``),
  else starts a local instance with ``workers`` CPUs (at most this machine's), without the
  dashboard, that never
  leaves loopback: every Ray process binds 127.0.0.1, usage statistics are off, and Ray's
  cloud-metadata probe (which it makes even then) meets a closed loopback port (checked
  with ``strace -f -e connect``: only 127.0.0.1 is ever connected to). Ray is an
  optional extra (``pip install 'dmarl[ray]'``); without it ``--engine ray`` is refused in one
  line.

Imports: stdlib, dmarl.errors; ray lazily (the only module that imports it).
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import multiprocessing
import multiprocessing.connection
import os
import signal
import socket
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any, Literal, TypeVar

from dmarl.errors import ConfigError, DmarlError

Engine = Literal["process", "ray"]
LOCAL_IP = "127.0.0.1"
"""A local Ray instance listens on loopback only (it would otherwise bind the host's address)."""
ENGINES: tuple[str, ...] = ("process", "ray")

WORKER_BYTES = 100 << 20
"""A lower bound of one local worker process's memory: a spawned worker that has flown a
paper-boxes rollout holds 150-270 MB (measured with ``dmarl evaluate --workers 2``)."""

T = TypeVar("T")
R = TypeVar("R")


def check_engine(engine: str, workers: int) -> Engine:
    """Validate ``--engine`` / ``--workers``; the engine, typed."""
    if engine not in ENGINES:
        raise ConfigError(f"unknown engine {engine!r}: expected one of {', '.join(ENGINES)}")
    if workers < 1:
        raise ConfigError(f"bad value for workers: {workers}; expected an integer >= 1")
    return engine  # type: ignore[return-value]  # checked just above


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask where the OS has one)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1  # pragma: no cover - macOS and Windows


def local_workers(workers: int) -> int:
    """The worker processes a local engine runs at ``--workers``: no more than the usable
    CPUs. The results do not depend on the count; more workers than CPUs only add their
    start-up (a spawned worker imports torch and builds its scene: 32 paper-boxes episodes of
    `evaluate` took 10.8 s on 32 workers on two cores, 0.67 s on one, 1.5 s capped at two)
    and their memory."""
    return max(1, min(workers, usable_cpus()))


def run_tasks(
    fn: Callable[[T], R],
    tasks: Sequence[T],
    engine: Engine = "process",
    workers: int = 1,
    on_done: Callable[[int, int], None] | None = None,
) -> list[R]:
    """``[fn(t) for t in tasks]``, computed by ``engine`` with ``workers`` workers."""
    check_engine(engine, workers)
    n = len(tasks)
    if engine == "ray":
        return _run_ray(fn, tasks, workers, on_done)
    workers = local_workers(workers)
    if workers == 1 or n <= 1:
        out = []
        for i, t in enumerate(tasks):
            out.append(fn(t))
            if on_done is not None:
                on_done(i + 1, n)
        return out
    pool = _pool(workers)
    with workers_start_masked():  # submit() starts the workers
        futures = [pool.submit(fn, t) for t in tasks]
    results = []
    for i, f in enumerate(futures):
        results.append(f.result())
        if on_done is not None:
            on_done(i + 1, n)
    return results


_POOLS: dict[int, ProcessPoolExecutor] = {}


def _pool(workers: int) -> ProcessPoolExecutor:
    """The process pool of ``workers`` workers, kept for the life of this process: a training
    run calls ``run_tasks`` once an update, and its workers keep their scenes and view caches
    between updates (starting a spawned worker costs about a second)."""
    pool = _POOLS.get(workers)
    if pool is None:
        pool = ProcessPoolExecutor(
            max_workers=workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=quiet_worker,  # no kernel death signal: calls from any thread may start workers
        )
        _POOLS[workers] = pool
        if len(_POOLS) == 1:
            atexit.register(shutdown_pools)
    return pool


def quiet_worker(death_signal: bool = False) -> None:
    """A worker process's start (a pool's ``initializer``).

    - Ctrl-C at a terminal reaches the whole process group, and the command (the parent) is
      the one to say "interrupted"; a worker just ends, without the traceback of whatever it
      was doing (8 of them for `evaluate --workers 2`).
    - A worker ends with the command. A command killed outright (SIGKILL, the OOM killer)
      left its workers behind, each holding its scene and views, blocked for good on the
      pool's queue once their task was done. Now a thread waits on the parent's sentinel
      (the pipe multiprocessing keeps to every child: it reads end-of-file when the parent
      dies, under every start method) and ends the worker as soon as the interpreter lets
      it run. On Linux ``death_signal`` also asks the kernel to kill the worker when the
      thread that started it ends, which reaches a worker stuck in a long native call too:
      pass it only for a pool whose every task is submitted by the thread that creates it
      (a pool starts its workers in the thread of a ``submit``).
    """
    signal.signal(signal.SIGINT, _end_quietly)
    if hasattr(signal, "pthread_sigmask"):  # what reached it while it started now ends it quietly
        signal.pthread_sigmask(signal.SIG_UNBLOCK, _MASKED)
    if death_signal and sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    parent = multiprocessing.parent_process()
    if parent is None or parent.sentinel is None:  # not a multiprocessing worker
        return
    threading.Thread(target=_watch_parent, args=(parent.sentinel,), name="dmarl-parent", daemon=True).start()


_MASKED = {signal.SIGINT, signal.SIGTERM}


@contextlib.contextmanager
def workers_start_masked() -> Iterator[None]:
    """Ctrl-C and SIGTERM held while pool workers start, in this process and in them.

    - In the worker: the signals are blocked in this thread while it starts them, as
      multiprocessing does for its resource tracker. A child starts with its parent's mask,
      so a Ctrl-C that reaches the whole process group while a worker starts waits in it
      until :func:`quiet_worker` has set its handler and unblocks it, instead of breaking its
      start with a partial traceback (2 runs in 13 of a review's, Ctrl-C in the first 0.3 s).
    - In this process: held (``signals_held``) and delivered once every worker has its start-up
      data. Blocking them in this thread alone is not enough, since another thread may take
      the signal and the interpreter then raises it here all the same. A stop between a
      worker's start and its data left it reading a closed pipe (an EOFError traceback).
    """
    from dmarl.stopping import signals_held

    with signals_held():
        if not hasattr(signal, "pthread_sigmask"):
            yield
            return
        previous = signal.pthread_sigmask(signal.SIG_BLOCK, _MASKED)
        try:
            yield
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, previous)


_PR_SET_PDEATHSIG = 1
_ORPHANED = 129
"""A worker's exit status once its parent died (128 + SIGHUP's number, as a hang-up)."""


def _watch_parent(sentinel: int) -> None:
    multiprocessing.connection.wait([sentinel])  # ready once the parent has died
    os._exit(_ORPHANED)


def _end_quietly(signum: int, frame: object) -> None:
    os._exit(128 + signum)


def shutdown_pools() -> None:
    """Stop every worker process this process started."""
    while _POOLS:
        _POOLS.popitem()[1].shutdown(wait=True, cancel_futures=True)


def ray_init(workers: int) -> None:
    """Join the cluster of ``RAY_ADDRESS``, or start a local instance with ``workers`` CPUs."""
    if not os.environ.get("RAY_ADDRESS"):
        # A local instance: Ray would otherwise look up the host's network address (a UDP
        # "connection" to a public resolver) and bind its agents there; this keeps every
        # socket on loopback. It must be set before ray is imported (its constants read it).
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    # No usage statistics: collecting them probes cloud metadata addresses (169.254.169.254).
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray  # optional scale-out engine
    except ImportError:
        raise ConfigError(
            "--engine ray needs Ray, which is not installed: pip install 'dmarl[ray]' "
            "(or use --engine process)"
        ) from None
    if ray.is_initialized():
        return
    address = os.environ.get("RAY_ADDRESS")
    if address:
        _check_reachable(address)
        try:
            ray.init(address=address, ignore_reinit_error=True, log_to_driver=False, configure_logging=False)
        except (ConnectionError, RuntimeError, ValueError) as e:
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise ConfigError(
                f"cannot join the Ray cluster RAY_ADDRESS={address!r} names ({first}): start it "
                "(ray start --head), or unset RAY_ADDRESS to run a local instance"
            ) from None
        return
    with _loopback_only():
        ray.init(
            num_cpus=workers,
            include_dashboard=False,
            ignore_reinit_error=True,
            log_to_driver=False,
            configure_logging=False,
            _node_ip_address=LOCAL_IP,
        )


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """A ``HOST:PORT`` (or ``ray://HOST:PORT``) address that takes no connection is one line
    within ``timeout_s``, not ``ray.init`` retrying for minutes; ``auto`` is Ray's to resolve."""
    hostport = address.removeprefix("ray://")
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit() or not host:
        return
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            pass
    except OSError as e:
        raise ConfigError(
            f"no Ray cluster answers at RAY_ADDRESS={address!r} ({e.strerror or e}): start it "
            "(ray start --head), or unset RAY_ADDRESS to run a local instance"
        ) from None


@contextlib.contextmanager
def _loopback_only() -> Iterator[None]:
    """While a local Ray instance starts (its processes copy this environment): its usage
    reporter asks cloud metadata services (169.254.169.254, metadata.google.internal) over
    HTTP whether usage statistics are on or off; pointing HTTP at a closed loopback port
    (loopback itself exempt) keeps every connection on this machine."""
    keys = ("HTTP_PROXY", "HTTPS_PROXY", "http_proxy", "https_proxy", "NO_PROXY", "no_proxy")
    saved = {k: os.environ.get(k) for k in keys}
    closed = f"http://{LOCAL_IP}:9"
    os.environ.update(
        {k: closed for k in keys[:4]}
        | {"NO_PROXY": "localhost,127.0.0.1,::1", "no_proxy": "localhost,127.0.0.1,::1"}
    )
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def ray_shutdown() -> None:
    """Stop the local Ray instance this process started (no-op without Ray or a cluster)."""
    try:
        import ray
    except ImportError:
        return
    if ray.is_initialized():
        ray.shutdown()


def _run_ray(
    fn: Callable[[T], R], tasks: Sequence[T], workers: int, on_done: Callable[[int, int], None] | None
) -> list[R]:
    # a local instance gets no more CPUs than this machine has (local_workers; the instance
    # lives on, so a later, larger call gets as many workers as a first, small one): Ray
    # refused a huge --workers (over 10**14 CPUs) with its own traceback, or timed out
    # starting one of 10**10. A cluster (RAY_ADDRESS) sizes its own.
    ray_init(workers if os.environ.get("RAY_ADDRESS") else local_workers(workers))
    import ray

    remote: Any = ray.remote(num_cpus=1)(_apply)
    refs = [remote.remote(fn, t) for t in tasks]
    results: list[R] = []
    for i, ref in enumerate(refs):
        try:
            results.append(ray.get(ref))
        except ray.exceptions.RayTaskError as e:
            rest = refs[i + 1 :]  # they would only fail the same way, or be lost: stopped, and
            for other in rest:  # fetched, so that Ray prints no "unhandled error" of them
                with contextlib.suppress(Exception):
                    ray.cancel(other, force=True)
            for other in rest:
                with contextlib.suppress(Exception):
                    ray.get(other, timeout=30)
            cause = getattr(e, "cause", None)
            if isinstance(cause, DmarlError):  # the task's own one line, not Ray's trace of it
                raise cause from None
            raise
        if on_done is not None:
            on_done(i + 1, len(refs))
    return results


def _apply(fn: Callable[[T], R], task: T) -> R:
    """What a Ray worker runs: ``fn`` travels by reference (any importable function)."""
    return fn(task)
