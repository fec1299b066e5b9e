"""Shared fixtures: the real-data folder (skips cleanly when absent), two zenoh clients.

Services keep a run log by default (``runs/`` in the working directory, which is the
repository's for the processes tests start): ``NBV_RUN_LOG=off`` here, inherited by every
child process, keeps them out of the repository; a test that wants a run log passes
``--run-log`` with a temporary directory.
"""

from __future__ import annotations

import os

import pytest

from common.data import DATA_ENV
from common.data import data_dir as _data_dir
from common.runlog import RUN_LOG_ENV

os.environ[RUN_LOG_ENV] = "off"


@pytest.fixture(scope="session")
def data_dir():
    root = _data_dir()
    if not (root / "stanford-bunny-scans").is_dir():
        pytest.skip(f"real data not found at {root} (set {DATA_ENV}); skipping data tests")
    return root


@pytest.fixture(scope="module")
def client_pair():
    """Two client sessions through a router in this process on a free loopback port (one
    set per test module)."""
    from helpers_zenoh import router_with_clients

    with router_with_clients(2) as (_, sessions):
        yield sessions
