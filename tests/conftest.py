"""Shared fixtures: the tiny mission config and a recorded tiny mission."""

from __future__ import annotations

import pytest

from dmarl.config import MissionConfig, preset


@pytest.fixture
def tiny() -> MissionConfig:
    return preset("tiny")
