from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


@pytest.fixture(scope="session")
def paper_scenario():
    from runtime.scenario.model import load_scenario

    return load_scenario(REPO / "deploy" / "scenarios" / "paper.toml")


@pytest.fixture(scope="session")
def tracker():
    from runtime.tracker_config import load_tracker

    return load_tracker(REPO / "deploy" / "tracker.toml")
