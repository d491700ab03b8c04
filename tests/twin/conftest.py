"""Shared fixtures for the twin tests: one tiny trained twin per session (seconds, not minutes)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from twin_tiny import TINY  # noqa: E402


@pytest.fixture(scope="session")
def tiny_run():
    from cellrt.twin import dataset, train

    data = dataset.synthetic(40, 6, seed=0)
    return data, train.train(data, train.config_from(TINY), replicates=1)


@pytest.fixture(scope="session")
def twin_path(tiny_run, tmp_path_factory) -> Path:
    from cellrt.twin import twinfile

    _, run = tiny_run
    path = tmp_path_factory.mktemp("twin") / "tiny.twin.npz"
    twinfile.save(path, run.saved.twin, run.header, run.extras)
    return path
