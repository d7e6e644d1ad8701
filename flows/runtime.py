"""Where flows get their Prefect API and their Dask task runner: built here, in one place.

Prefect: when PREFECT_API_URL is set the user's server is used. Otherwise `prefect_api()` starts a
real server on loopback for the duration of the command and stops it (by PID) afterwards. Ephemeral
mode is never used: combined with Dask each worker would start its own temporary server and task runs
would go unrecorded (STACK.md).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

from pipeline.errors import ShapeFlowError

# Quiet, offline-friendly defaults for every process we start (the flow, the server, Dask workers).
QUIET_ENV = {
    "DO_NOT_TRACK": "1",
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "90",
    "DASK_LOGGING__DISTRIBUTED": "warning",
    "PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL": "WARNING",
    "PREFECT_UI_ENABLED": "false",
    # torch's OpenMP threads sleep instead of spinning when they wait: with spinning, a busy machine (other
    # processes on the same cores) made training and embedding 6-10x slower (measured, see bench/).
    "OMP_WAIT_POLICY": "PASSIVE",
}
# Work inside a Dask worker uses one thread: parallelism comes from the workers, not from BLAS/torch.
WORKER_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
LOCAL_CLUSTER_KWARGS = {
    "threads_per_worker": 1,
    "processes": True,
    "dashboard_address": None,
    "env": WORKER_ENV,
}


def apply_quiet_env() -> None:
    """Set QUIET_ENV defaults (the user's own settings win). Call before Prefect is imported."""
    for key, value in QUIET_ENV.items():
        os.environ.setdefault(key, value)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _prefect_executable() -> str:
    beside = Path(sys.executable).with_name("prefect")
    found = str(beside) if beside.exists() else shutil.which("prefect")
    if not found:
        raise ShapeFlowError("the `prefect` command is not installed in this environment")
    return found


def wait_healthy(api_url: str, timeout_s: float, process: subprocess.Popen | None = None) -> None:
    """Poll GET {api_url}/health until it answers 200; raise if the process dies or time runs out."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process is not None and process.poll() is not None:
            raise ShapeFlowError(f"the Prefect server exited with code {process.returncode} while starting")
        try:
            with urllib.request.urlopen(f"{api_url}/health", timeout=2) as response:
                if response.status == 200:
                    return
        except OSError:
            pass
        time.sleep(0.5)
    raise ShapeFlowError(f"the Prefect server at {api_url} did not become healthy within {timeout_s:.0f} s")


def stop_process(process: subprocess.Popen, timeout_s: float = 20.0) -> None:
    """SIGTERM the process group we started (by its PID), then SIGKILL if it does not go."""
    if process.poll() is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGTERM)
    try:
        process.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
        process.wait(timeout=10)


def start_prefect_server(
    port: int | None = None, log_path: Path | None = None, timeout_s: float = 120.0
) -> tuple[subprocess.Popen, str]:
    """Start `prefect server start` on 127.0.0.1 in its own process group; returns (process, api_url)."""
    apply_quiet_env()
    port = port or _free_port()
    api_url = f"http://127.0.0.1:{port}/api"
    log_path = log_path or Path(tempfile.gettempdir()) / f"shapeflow-prefect-server-{port}.log"
    log = open(log_path, "ab")  # noqa: SIM115 - handed to the child, closed with it
    env = {**os.environ, "PREFECT_API_URL": api_url}
    process = subprocess.Popen(
        [
            _prefect_executable(),
            "server",
            "start",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--analytics-off",
            "--no-ui",
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        env=env,
        start_new_session=True,
    )
    log.close()
    try:
        wait_healthy(api_url, timeout_s, process)
    except BaseException:
        stop_process(process)
        raise
    return process, api_url


@contextlib.contextmanager
def prefect_api() -> Iterator[str]:
    """Yield a Prefect API URL: the user's (PREFECT_API_URL) or a loopback server living for this block."""
    apply_quiet_env()
    from prefect.settings import PREFECT_API_URL, temporary_settings

    existing = os.environ.get("PREFECT_API_URL")
    if existing:
        with temporary_settings({PREFECT_API_URL: existing}):
            yield existing
        return
    print(
        "PREFECT_API_URL is not set: starting a Prefect server on 127.0.0.1 for this run ...",
        file=sys.stderr,
        flush=True,
    )
    process, api_url = start_prefect_server()
    # Dask workers are separate processes: they learn the URL from the environment they inherit.
    os.environ["PREFECT_API_URL"] = api_url
    try:
        with temporary_settings({PREFECT_API_URL: api_url}):
            yield api_url
    finally:
        _drain_prefect_clients()
        os.environ.pop("PREFECT_API_URL", None)
        stop_process(process)


def _drain_prefect_clients(timeout_s: float = 15.0) -> None:
    """Send queued logs and events before the server goes; else they retry against a dead port at exit."""
    from prefect.events.worker import EventsWorker
    from prefect.logging.handlers import APILogWorker

    for service in (APILogWorker, EventsWorker):
        with contextlib.suppress(Exception):
            service.drain_all(timeout=timeout_s)


def dask_task_runner(address: str | None = None, n_workers: int = 2):
    """A DaskTaskRunner: on the cluster at `address`, or on a LocalCluster of `n_workers` processes."""
    from prefect_dask import DaskTaskRunner

    client_kwargs = {"direct_to_workers": True}
    if address:
        return DaskTaskRunner(address=address, client_kwargs=client_kwargs)
    return DaskTaskRunner(cluster_kwargs={"n_workers": n_workers, **LOCAL_CLUSTER_KWARGS}, client_kwargs=client_kwargs)


@contextlib.contextmanager
def dask_cluster(address: str | None = None, n_workers: int = 2) -> Iterator[str]:
    """Yield a scheduler address: `address` itself, or a LocalCluster's that lives for this block.

    Start it inside `prefect_api()`: the workers inherit PREFECT_API_URL from this process's environment.
    """
    if address:
        yield address
        return
    from distributed import LocalCluster

    cluster = LocalCluster(n_workers=n_workers, **LOCAL_CLUSTER_KWARGS)
    try:
        yield cluster.scheduler_address
    finally:
        cluster.close()
