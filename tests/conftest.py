"""Shared fixtures: the tiny mission config and a recorded tiny mission."""

from __future__ import annotations

from pathlib import Path

import pytest

from dmarl.config import MissionConfig, preset


@pytest.fixture
def tiny() -> MissionConfig:
    return preset("tiny")
