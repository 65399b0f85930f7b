"""Fixtures of the sweep tests: one LocalCluster of 2 worker processes for the whole session."""

from __future__ import annotations

import os

import pytest


@pytest.fixture(scope="session")
def local_client():
    from distributed import Client, LocalCluster

    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                           host="127.0.0.1")
    client = Client(cluster)
    yield client
    client.close()
    cluster.close()
