"""Scale-out on an existing Dask cluster, and two runs on one catalog at once.

The cluster is what a user has: `dask scheduler` and two `dask worker` processes (here on 127.0.0.1, each
with PREFECT_API_URL in its environment); the pipeline is pointed at it by `dask_address`, the parameter
behind `shapeflow run --dask-address` and the deployments' `dask_address`. Every process started here is
stopped by its PID and its process group checked to be gone.
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import time

import pytest

from flows.environment import WORKER_ENV
from flows.pipeline import pipeline_flow
from flows.registry import load_catalog
from pipeline import store
from pipeline.lock import StoreLock
from tests.flows.test_deployment import BIN, start_background, stop_and_assert_gone, write_tiny_catalog

pytestmark = [pytest.mark.server, pytest.mark.slow]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@contextlib.contextmanager
def users_cluster(tmp_path, prefect_server: str, workers: dict[str, list[str]]):
    """A user's Dask cluster on loopback: `dask scheduler` and one single-threaded `dask worker` per name
    (with its extra arguments), each with PREFECT_API_URL; yields (address, processes) once every worker
    is up, and stops them by PID, workers first."""
    from distributed import Client

    address = f"tcp://127.0.0.1:{free_port()}"
    env = {**os.environ, **WORKER_ENV, "PREFECT_API_URL": prefect_server}
    dask = str(BIN / "dask")
    scheduler = [dask, "scheduler", "--host", "127.0.0.1", "--port", address.rsplit(":", 1)[1], "--no-dashboard"]
    processes = [start_background(scheduler, tmp_path / "scheduler.log", env)]
    try:
        for name, extra in workers.items():
            worker = [dask, "worker", address, "--nthreads", "1", "--name", name, "--host", "127.0.0.1"]
            worker += ["--no-dashboard", *extra]
            processes.append(start_background(worker, tmp_path / f"worker-{name}.log", env))
        with Client(address, timeout="60s") as client:
            client.wait_for_workers(len(workers), timeout=120)
        yield address, processes
    finally:
        for process in reversed(processes):  # workers first, then the scheduler
            stop_and_assert_gone(process)


def run_tiny_on(address: str, catalog_file, stages: str) -> dict:
    """The pipeline flow's `stages` of catalog `tiny` on the Dask cluster at `address`."""
    return pipeline_flow(
        catalog_name="tiny", catalog_file=str(catalog_file), stages=stages, dask_address=address, show_progress=False
    )


@pytest.fixture
def external_cluster(tmp_path, prefect_server):
    """`dask scheduler` + two single-threaded `dask worker`s on loopback; yields (address, processes)."""
    with users_cluster(tmp_path, prefect_server, {"w0": [], "w1": []}) as cluster:
        yield cluster


def test_pipeline_runs_on_an_existing_cluster(tmp_path, external_cluster):
    from distributed import Client
    from distributed.utils import key_split

    address, processes = external_cluster
    catalog_file = write_tiny_catalog(tmp_path, count=5)
    with Client(address) as client:
        client.get_task_stream()  # installs the scheduler's task-stream plugin: it records from now on
        workers = {w["name"]: a for a, w in client.scheduler_info()["workers"].items()}
        assert set(workers) == {"w0", "w1"}
        # the workers got PREFECT_API_URL (else each would start its own temporary server)
        assert set(client.run(lambda: os.environ.get("PREFECT_API_URL")).values()) == {os.environ["PREFECT_API_URL"]}

        run = run_tiny_on(address, catalog_file, "preprocess,train,canonicalize")
        records = client.get_task_stream()

    assert run["summaries"]["preprocess"]["processed"] == 5
    assert run["summaries"]["canonicalize"]["processed"] == 5
    catalog = load_catalog(catalog_file, "tiny")
    assert len(store.read_manifest(catalog.store_path, "canonicalize")["ready"]) == 5
    # the Dask stages ran on the two external workers: preprocess's survey and its shapes in 2 chunks each
    # (4 + 1 shapes) side by side, canonicalize in 1, each a task of the one stage runner; no LocalCluster
    # was started (its workers would not be in this scheduler's stream)
    assert all(r["status"] == "OK" for r in records)
    assert [key_split(r["key"]) for r in records] == ["stage_chunk"] * 5
    assert {r["worker"] for r in records} == set(workers.values())
    assert all(p.poll() is None for p in processes)  # the cluster outlives the run: it is the user's


def test_a_second_run_on_the_same_catalog_is_refused(tmp_path, prefect_server):
    # The first run trains "forever" (stopped below), so it surely holds the store when the second starts.
    catalog_file = write_tiny_catalog(
        tmp_path,
        train={
            "train": {"steps": 5, "val_every": 0, "checkpoint_every": 100000, "batch_pairs": 2, "points_per_shape": 64}
        },
    )
    store_path = load_catalog(catalog_file, "tiny").store_path
    lock = StoreLock(store_path).path
    command = [
        str(BIN / "shapeflow"),
        "run",
        "tiny",
        "--catalog-file",
        str(catalog_file),
        "--workers",
        "1",
        "--no-progress",
    ]
    first = start_background([*command, "--stages", "preprocess,train", "--steps", "1000000"], tmp_path / "first.log")
    try:
        deadline = time.monotonic() + 120
        while not lock.exists():
            assert first.poll() is None, (tmp_path / "first.log").read_text()[-3000:]
            assert time.monotonic() < deadline, "the first run never took the store lock"
            time.sleep(0.2)
        second = subprocess.run(
            [*command, "--stages", "preprocess"], capture_output=True, text=True, timeout=180, stdin=subprocess.DEVNULL
        )
        assert first.poll() is None  # still holding the store: the refusal was not a race with its end
    finally:
        stop_and_assert_gone(first)
    assert second.returncode == 2, second.stdout + second.stderr
    assert f"held by shapeflow run tiny (pid {first.pid}" in second.stderr and "--wait" in second.stderr
    # the lock of a stopped run is free for the next one
    with StoreLock(store_path, owner="next run"):
        assert lock.exists()
    assert not lock.exists()
