"""The Ray edge: the only module of dmarl that imports ``ray`` (ruff's banned-api keeps it so).

Ray is the scale-out engine of DESIGN.md 9, an optional extra (``pip install 'dmarl[ray]'``;
the ``dev`` extra has it so the tests run it). Two calls:

- :func:`ray_session`: a context in which Ray is up. With ``RAY_ADDRESS`` set (``ray://host:10001``
  for a remote cluster, ``host:6379`` or ``auto`` for one this machine belongs to) it connects
  there; otherwise it starts a local instance with ``num_cpus`` CPUs, without the dashboard,
  and shuts it down at the end. A session already running in this process is reused and left
  running.
- :func:`run_tasks`: ``fn(*args)`` for every argument tuple, each a Ray task holding
  ``num_cpus`` CPUs; the results in the order of the calls.

On a cluster every node needs dmarl installed and the files the tasks name (recordings,
output folders) on a shared file system. Imports: ray (lazily, on first use), dmarl.errors.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any, TypeVar

from dmarl.errors import ConfigError

T = TypeVar("T")
ADDRESS_VARIABLE = "RAY_ADDRESS"


def _ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ConfigError(
            "this needs Ray, which is not installed: pip install 'dmarl[ray]' (or use --engine process)"
        ) from None
    return ray


def available() -> bool:
    """Whether Ray can be imported."""
    try:
        _ray()
    except ConfigError:
        return False
    return True


@contextmanager
def ray_session(num_cpus: int | None = None) -> Iterator[str]:
    """Ray up for the duration (see the module doc); yields where it runs."""
    ray = _ray()
    if ray.is_initialized():
        yield "running"
        return
    address = os.environ.get(ADDRESS_VARIABLE, "").strip()
    try:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
    except (ConnectionError, RuntimeError, ValueError) as e:
        where = f"the cluster at {ADDRESS_VARIABLE}={address}" if address else "a local instance"
        raise ConfigError(f"Ray could not start ({where}): {e}") from None
    try:
        yield address or "local"
    finally:
        ray.shutdown()


def run_tasks(fn: Callable[..., T], calls: Sequence[tuple[Any, ...]], num_cpus: float = 1.0) -> list[T]:
    """``[fn(*args) for args in calls]``, each call a Ray task of ``num_cpus`` CPUs (inside
    :func:`ray_session`)."""
    ray = _ray()
    remote = ray.remote(num_cpus=num_cpus)(fn)
    return list(ray.get([remote.remote(*args) for args in calls]))
