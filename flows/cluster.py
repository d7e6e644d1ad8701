"""The Dask cluster of a command or a pipeline run: started (or connected to) when a stage first has work.

`dask_cluster(address, n_workers)` yields a `Cluster`: the user's scheduler at `address`, or a LocalCluster
of `n_workers` single-threaded processes that is started only when a stage submits its first task (a run
in which no stage has work starts no cluster) and closed when the block ends. Every stage of a run shares
it through `dask_task_runner(cluster)`. Its dashboard (bokeh) listens on loopback; the URL is printed and
logged to the flow run when the cluster starts. Start it inside `flows.runtime.prefect_api()`: the workers
inherit PREFECT_API_URL from this process's environment. `placed(task, resources)` sends a task that asks
for resources (the train stage's GPUs) to a worker of the user's cluster that has them.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator

from prefect_dask import DaskTaskRunner

from flows.environment import WORKER_ENV
from flows.interrupts import suppressed
from flows.runtime import kill_workers

LOCAL_CLUSTER_KWARGS = {
    "threads_per_worker": 1,
    "processes": True,
    "dashboard_address": "127.0.0.1:0",  # a free port on loopback (an SSH tunnel reaches it from elsewhere)
    "env": WORKER_ENV,
}
CLIENT_KWARGS = {"direct_to_workers": True}  # results travel from the workers, not through the scheduler


class Cluster:
    """A Dask scheduler address, known at once (the user's) or made on first use (a LocalCluster)."""

    def __init__(self, address: str | None = None, n_workers: int = 2):
        if n_workers < 1:
            raise ValueError(f"a LocalCluster needs at least one worker, got {n_workers}")
        self._address, self.n_workers = address, n_workers
        # A scheduler of the user's (its workers may have resources), not a LocalCluster of ours.
        self.external = address is not None
        self.local = None  # the LocalCluster we started, if any
        self.started = False  # whether any stage used the cluster
        self.dashboard_link: str | None = None

    def address(self) -> str:
        """The scheduler's address; starts the LocalCluster the first time when there is none."""
        if self._address is None:
            from distributed import LocalCluster

            from shapeflow_model import fused

            fused.prepare()  # the CPU engine found or built once here, before any worker would
            self.local = LocalCluster(n_workers=self.n_workers, **LOCAL_CLUSTER_KWARGS)
            self._address = self.local.scheduler_address
        self.started = True
        return self._address

    def connected(self, dashboard_link: str | None) -> None:
        """Called with the client's dashboard link: printed (and logged to the run) once."""
        if self.dashboard_link or not dashboard_link:
            return
        self.dashboard_link = dashboard_link
        print(f"Dask dashboard: {dashboard_link}", file=sys.stderr, flush=True)
        with suppressed():  # outside a flow run there is no run logger
            from prefect import get_run_logger

            get_run_logger().info(f"Dask dashboard: {dashboard_link}")

    def __getstate__(self) -> dict:
        # Prefect ships the flow's context (its task runner, so this object) with every task to the workers:
        # only what names the cluster travels, never the LocalCluster itself (it holds loops and sockets).
        return {**self.__dict__, "local": None}

    def summary(self) -> dict:
        return {"started": self.started, "dashboard": self.dashboard_link, "local": self.local is not None}

    def close(self) -> None:
        if self.local is not None:
            self.local.close()
            self.local = None


@contextlib.contextmanager
def dask_cluster(address: str | None = None, n_workers: int = 2) -> Iterator[Cluster]:
    """A `Cluster` for this block (see the module docstring); a LocalCluster it started is closed after."""
    cluster = Cluster(address, n_workers)
    try:
        yield cluster
    finally:
        if not isinstance(sys.exc_info()[1], Exception | None):  # interrupted: Ctrl-C, Prefect's TerminationSignal
            kill_workers(cluster.local)
        cluster.close()


class LazyDaskTaskRunner(DaskTaskRunner):
    """A DaskTaskRunner whose client connects to `cluster` when the first task is submitted."""

    def __init__(self, cluster: Cluster, client_kwargs: dict | None = None):
        super().__init__(client_kwargs=client_kwargs or dict(CLIENT_KWARGS))
        self.cluster = cluster

    @property
    def client(self):
        if self._client is None:
            self.address = self.cluster.address()
        client = DaskTaskRunner.client.fget(self)
        self.cluster.connected(client.dashboard_link)
        return client

    def duplicate(self) -> LazyDaskTaskRunner:
        return type(self)(self.cluster, self.client_kwargs)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, LazyDaskTaskRunner) and other.cluster is self.cluster


def on_users_cluster() -> bool:
    """Whether the flow running now has a Dask task runner on a scheduler of the user's (--dask-address)."""
    from prefect.context import FlowRunContext

    runner = getattr(FlowRunContext.get(), "task_runner", None)
    if isinstance(runner, LazyDaskTaskRunner):
        return runner.cluster.external
    return isinstance(runner, DaskTaskRunner) and bool(runner.address)


def placed(task, resources: dict[str, float] | None):
    """`task` itself (called, it runs in this process), or, when it asks for `resources` and the flow runs on
    a cluster of the user's, a function that submits it there annotated with them (the scheduler gives it to
    a worker started with `--resources`) and waits. A LocalCluster's workers have none: this process runs it."""
    if not resources or not on_users_cluster():
        return task

    def submit(*args, **kwargs):
        import dask

        with dask.annotate(resources=dict(resources)):
            return task.submit(*args, **kwargs).result()

    return submit


def dask_task_runner(address: Cluster | str | None = None, n_workers: int = 2) -> DaskTaskRunner:
    """A DaskTaskRunner on `address`: a shared `Cluster`, a scheduler address, or (None) a LocalCluster of
    `n_workers` processes of the runner's own, started on its first task and closed with the flow."""
    if isinstance(address, Cluster):
        return LazyDaskTaskRunner(address)
    if address:
        return DaskTaskRunner(address=address, client_kwargs=dict(CLIENT_KWARGS))
    kwargs = {"n_workers": n_workers, **LOCAL_CLUSTER_KWARGS}
    return DaskTaskRunner(cluster_kwargs=kwargs, client_kwargs=dict(CLIENT_KWARGS))
