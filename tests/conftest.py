"""Shared fixtures: the tiny mission config, and a view store of the test session's own.

Every test runs with ``DMARL_CACHE_DIR`` pointing at a fresh folder of this session (never
the user's cache); renders made by one test are reused by the next, as in real use. Tests
that need an empty store or none at all set their own.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

from dmarl.config import MissionConfig, preset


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
