"""Where flows get their Prefect API (and, in flows/cluster.py, their Dask cluster): built in one place.

Prefect: when PREFECT_API_URL is set the user's server is used. Otherwise `prefect_api(home)` starts a
real server on loopback for the duration of the command (`flows.server`), with its own PREFECT_HOME
(the catalog's, under the data root; a temporary one without a catalog), and stops it (by PID)
afterwards; it dies with the command even on kill -9. Ephemeral mode is never used: combined with
Dask each worker would start its own temporary server and task runs would go unrecorded (docs/STACK.md).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

from flows.environment import apply_quiet_env
from flows.interrupts import suppressed


def kill_workers(cluster) -> None:
    """Kill a LocalCluster's worker processes by PID, not restarted (a command interrupted: a busy worker
    outlived the scheduler, logging tracebacks); their items' children die with them, every write is atomic."""
    for nanny in list(cluster.workers.values()) if cluster is not None else []:
        nanny.close_gracefully("interrupted")  # its nanny restarts it no more
        with contextlib.suppress(ProcessLookupError, TypeError):
            os.kill(nanny.pid, signal.SIGKILL)


@contextlib.contextmanager
def prefect_api(home: Path | None = None) -> Iterator[str]:
    """Yield a Prefect API URL: the user's (PREFECT_API_URL) or a loopback server living for this block,
    whose PREFECT_HOME is `home` (None: a temporary folder, removed afterwards)."""
    apply_quiet_env()
    existing = os.environ.get("PREFECT_API_URL")
    if existing:
        from prefect.settings import PREFECT_API_URL, temporary_settings

        with temporary_settings({PREFECT_API_URL: existing}):
            yield existing
        return
    scratch = None if home is not None else Path(tempfile.mkdtemp(prefix="shapeflow-prefect-"))
    try:
        with _own_server(home or scratch) as api_url:
            yield api_url
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)


_OWN_API: list[str] = []  # the API URL of the server this process started and still runs, if any


def private_server() -> bool:
    """Whether the Prefect API in use is the loopback server this command started for itself (no one else's:
    its store lock alone serialises the writers of a catalog, see flows/pipeline.py)."""
    return bool(_OWN_API) and os.environ.get("PREFECT_API_URL") == _OWN_API[-1]


@contextlib.contextmanager
def _own_server(home: Path) -> Iterator[str]:
    saved = {key: os.environ.get(key) for key in ("PREFECT_API_URL", "PREFECT_HOME")}
    os.environ["PREFECT_HOME"] = str(home)  # before Prefect is first imported: it creates its home then
    from prefect.settings import PREFECT_API_URL, PREFECT_HOME, temporary_settings

    from flows.server import start_prefect_server, stop_process
    from pipeline import diskspace

    print(
        "PREFECT_API_URL is not set: starting a Prefect server on 127.0.0.1 for this run ...",
        file=sys.stderr,
        flush=True,
    )
    diskspace.require("the Prefect server", home, diskspace.PREFECT_SERVER_BYTES)  # its database lives there
    process, api_url = start_prefect_server(home=home)
    # Dask workers are separate processes: they learn the URL (and the home) from the environment they inherit.
    os.environ["PREFECT_API_URL"] = api_url
    _OWN_API.append(api_url)
    try:
        with temporary_settings({PREFECT_API_URL: api_url, PREFECT_HOME: str(home)}):
            yield api_url
    finally:
        _OWN_API.remove(api_url)
        _drain_prefect_clients()
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
        stop_process(process)


def _drain_prefect_clients(timeout_s: float = 15.0) -> None:
    """Send queued logs and events before the server goes; else they retry against a dead port at exit."""
    from prefect.events.worker import EventsWorker
    from prefect.logging.handlers import APILogWorker

    for service in (APILogWorker, EventsWorker):
        with suppressed():
            service.drain_all(timeout=timeout_s)


@contextlib.contextmanager
def catalog_slot(catalog_name: str, logger=None, wait: bool = True) -> Iterator[None]:
    """Hold the catalog's Prefect concurrency slot (a global limit of 1 named `shapeflow-catalog-<name>`)
    for this block: a second pipeline run of the same catalog on the same server waits here, queued, until
    the first ends (its slot is a lease: a run killed with -9 frees it when the lease expires). With
    `wait=False` a busy slot is refused at once (StoreError) instead."""
    from prefect.client.orchestration import get_client
    from prefect.concurrency.sync import concurrency
    from prefect.exceptions import ObjectAlreadyExists, ObjectNotFound

    from pipeline.errors import StoreError

    name = f"shapeflow-catalog-{catalog_name}"
    with get_client(sync_client=True) as client:
        with contextlib.suppress(ObjectAlreadyExists):  # a run starting at the same moment made it first
            client.upsert_global_concurrency_limit_by_name(name, limit=1)
        with contextlib.suppress(ObjectNotFound):
            busy = client.read_global_concurrency_limit_by_name(name).active_slots
            if busy and not wait:
                raise StoreError(f"catalog {catalog_name}: another run holds its Prefect concurrency slot ({name})")
            if busy and logger is not None:
                logger.info(f"catalog {catalog_name}: another run holds its slot ({name}); waiting for it to end")
    started = time.monotonic()
    with concurrency(name, occupy=1, strict=True, timeout_seconds=None if wait else 30):
        if logger is not None and time.monotonic() - started > 1:
            logger.info(f"catalog {catalog_name}: slot taken after waiting {time.monotonic() - started:.0f} s")
        yield
