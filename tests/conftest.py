"""Shared fixtures: the tiny mission config, a long flight of it to stop in the middle, a
view store of the test session's own, and a full disk under a view store's folder.

Every test runs with ``DMARL_CACHE_DIR`` pointing at a fresh folder of this session (never
the user's cache); renders made by one test are reused by the next, as in real use. Tests
that need an empty store or none at all set their own.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from dmarl.config import MissionConfig, preset

LONG_FLIGHT = ["fly", "--preset", "tiny", "--policy", "random", "--seed", "9", "--episodes", "200"]
"""A tiny mission long enough to be stopped while it flies (``--out`` is added)."""


@pytest.fixture(autouse=True, scope="session")
def _ctrl_c_as_on_a_terminal() -> Iterator[None]:
    """Ctrl-C behaves as in a foreground terminal, also when the suite runs as a background
    job (``cmd &`` starts with SIGINT ignored, and Python then never raises
    KeyboardInterrupt; the stop tests would see nothing). Children inherit the default."""
    saved = signal.getsignal(signal.SIGINT)
    if saved == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, saved)


@pytest.fixture(autouse=True, scope="session")
def _session_view_store(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    saved = {k: os.environ.get(k) for k in ("DMARL_CACHE_DIR", "DMARL_CACHE", "DMARL_CACHE_MAX_MB")}
    os.environ["DMARL_CACHE_DIR"] = str(tmp_path_factory.mktemp("view-store"))
    os.environ.pop("DMARL_CACHE", None)
    os.environ.pop("DMARL_CACHE_MAX_MB", None)
    yield
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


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


@pytest.fixture
def full_disk_under(monkeypatch: pytest.MonkeyPatch) -> Callable[[Path], None]:
    """full_disk_under(folder): for the rest of the test, every temporary file made inside
    ``folder`` (each view store entry is written to one, then renamed) writes to the
    kernel's /dev/full, so each of its writes fails with ENOSPC as on a full disk; the file
    itself is made, as on a full disk it would be. Nothing else is touched: a recording
    written elsewhere meanwhile writes as ever."""
    if not os.path.exists("/dev/full"):
        pytest.skip("needs /dev/full (Linux)")
    real = tempfile.mkstemp
    roots: list[Path] = []

    def mkstemp(
        suffix: str | None = None, prefix: str | None = None, dir: str | None = None, text: bool = False
    ) -> tuple[int, str]:
        fd, name = real(suffix, prefix, dir, text)
        if dir is not None and any(Path(dir).resolve().is_relative_to(r) for r in roots):
            full = os.open("/dev/full", os.O_WRONLY)
            os.dup2(full, fd)
            os.close(full)
        return fd, name

    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)
    return lambda folder: roots.append(Path(folder).resolve())
