"""Session fixtures: a real Prefect server and a real Dask cluster on loopback, stopped by PID at the end."""

from __future__ import annotations

import os

import pytest

from flows.runtime import apply_quiet_env, start_prefect_server, stop_process

apply_quiet_env()


@pytest.fixture(scope="session")
def prefect_server(tmp_path_factory):
    """A `prefect server start` subprocess on a free loopback port, with its own PREFECT_HOME."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    home = tmp_path_factory.mktemp("prefect_home")
    os.environ["PREFECT_HOME"] = str(home)
    process, api_url = start_prefect_server(log_path=home / "server.log")
    os.environ["PREFECT_API_URL"] = api_url  # inherited by the Dask workers started below
    try:
        with temporary_settings({PREFECT_API_URL: api_url}):
            yield api_url
    finally:
        os.environ.pop("PREFECT_API_URL", None)
        stop_process(process)
        assert process.poll() is not None


@pytest.fixture(scope="session")
def dask_cluster(prefect_server):
    """A LocalCluster of two single-threaded worker processes; yields its scheduler address."""
    from flows.runtime import dask_cluster as local_cluster

    with local_cluster(n_workers=2) as address:
        yield address
