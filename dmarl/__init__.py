"""dmarl: record, replay and learn from multi-drone scanning missions.

``from dmarl import make_env`` gives the PettingZoo ParallelEnv of a mission; it is
imported lazily so that ``import dmarl`` (and ``dmarl --help``) stays fast.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

if TYPE_CHECKING:
    from dmarl.env import make_env as make_env


def __getattr__(name: str) -> Any:
    if name == "make_env":
        from dmarl.env import make_env

        return make_env
    raise AttributeError(f"module 'dmarl' has no attribute {name!r}")


__all__ = ["__version__", "make_env"]
