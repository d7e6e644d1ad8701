"""The train stage placed by the cluster. On a cluster of the user's (`dask scheduler`, one `dask worker
--resources GPU=2` and one without, on 127.0.0.1), a catalog asking for GPUs (`train: {gpus: 2}`) has its
train task run on the resourced worker, there as 2 data-parallel ranks (this machine has no GPU: the
resource is only a label, and the ranks train on its CPU with gloo). Without a cluster of the user's the
task runs in the flow's own process, as it does without GPUs. Every process started is stopped by its PID."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from prefect import flow, task

from flows.cluster import Cluster, dask_task_runner, placed
from tests.conftest import TINY_SECTIONS
from tests.flows.test_cluster import run_tiny_on, users_cluster
from tests.flows.test_deployment import write_tiny_catalog

pytestmark = [pytest.mark.server, pytest.mark.slow]


@task
def probe() -> int:
    return os.getpid()


@flow
def where_probe_runs() -> bool:
    return placed(probe, {"GPU": 1}) is probe  # the task itself: it would run in this process


def test_without_a_cluster_of_the_users_a_task_asking_for_gpus_runs_here(prefect_server):
    assert placed(probe, {"GPU": 1}) is probe and placed(probe, None) is probe  # outside a flow
    local, users = Cluster(None, n_workers=1), Cluster("tcp://127.0.0.1:1")
    assert not local.external and users.external
    assert where_probe_runs.with_options(task_runner=dask_task_runner(local))()  # a LocalCluster: here
    assert not where_probe_runs.with_options(task_runner=dask_task_runner(users))()  # sent to the user's
    assert not local.started and not users.started  # deciding started and reached no cluster


@pytest.fixture
def gpu_cluster(tmp_path, prefect_server):
    """`dask scheduler` + worker `gpu` (--resources GPU=2) + worker `cpu` on loopback; yields the address."""
    with users_cluster(tmp_path, prefect_server, {"gpu": ["--resources", "GPU=2"], "cpu": []}) as (address, _):
        yield address


def test_the_train_task_lands_on_the_gpu_worker_and_trains_there_on_two_ranks(tmp_path, gpu_cluster):
    from distributed import Client
    from distributed.utils import key_split

    catalog_file = write_tiny_catalog(tmp_path, count=4, train={**TINY_SECTIONS["train"], "gpus": 2})
    with Client(gpu_cluster) as client:
        client.get_task_stream()  # the scheduler records from now on
        info = client.scheduler_info()["workers"]
        workers = {w["name"]: a for a, w in info.items()}
        assert {w["name"]: w["resources"] for w in info.values()} == {"gpu": {"GPU": 2}, "cpu": {}}
        run = run_tiny_on(gpu_cluster, catalog_file, "preprocess,train")
        records = client.get_task_stream()

    trained = [r for r in records if key_split(r["key"]) == "train_task"]
    assert len(trained) == 1 and trained[0]["status"] == "OK"
    assert trained[0]["worker"] == workers["gpu"]  # the one worker with the resource
    assert {key_split(r["key"]) for r in records} == {"stage_chunk", "train_task"}
    summary = run["summaries"]["train"]
    assert summary["trained"] and summary["steps"] == 4 and (summary["world_size"], summary["gpus"]) == (2, 2)
    assert Path(summary["checkpoint"]).is_file() and len(run["summaries"]["preprocess"]["failed"]) == 0
