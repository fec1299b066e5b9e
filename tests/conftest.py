"""Shared fixtures: the real-data folder (skips cleanly when absent)."""

from __future__ import annotations

import pytest

from common.data import DATA_ENV
from common.data import data_dir as _data_dir


@pytest.fixture(scope="session")
def data_dir():
    root = _data_dir()
    if not (root / "stanford-bunny-scans").is_dir():
        pytest.skip(f"real data not found at {root} (set {DATA_ENV}); skipping data tests")
    return root
