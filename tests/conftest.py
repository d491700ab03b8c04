from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

import procs  # noqa: E402


@pytest.fixture
def bus_endpoint() -> str:
    return procs.endpoint()


@pytest.fixture
def router(bus_endpoint):
    p = procs.start_router(bus_endpoint)
    yield bus_endpoint
    procs.stop(p)


@pytest.fixture(autouse=True)
def _no_leftover_processes():
    yield
    procs.stop_all()
