"""Shared fixtures: the tiny mission config, and a long flight of it to stop in the middle."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from dmarl.config import MissionConfig, preset

LONG_FLIGHT = ["fly", "--preset", "tiny", "--policy", "random", "--seed", "9", "--episodes", "200"]
"""A tiny mission long enough to be stopped while it flies (``--out`` is added)."""


@pytest.fixture
def tiny() -> MissionConfig:
    return preset("tiny")


@pytest.fixture
def long_flight() -> Callable[..., subprocess.Popen[str]]:
    """start(recording, min_bytes, **popen) runs LONG_FLIGHT into ``recording`` and returns
    once the file holds ``min_bytes`` (or after two minutes; the caller checks the size)."""

    def start(rec: Path, min_bytes: int, **popen: object) -> subprocess.Popen[str]:
        proc: subprocess.Popen[str] = subprocess.Popen(  # type: ignore[call-overload]
            [sys.executable, "-m", "dmarl", *LONG_FLIGHT, "--out", str(rec)], text=True, **popen
        )
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and (not rec.exists() or rec.stat().st_size < min_bytes):
            time.sleep(0.1)
        return proc

    return start
