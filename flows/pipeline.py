"""The top-level Prefect flow: the registry's stages in order (preprocess -> ... -> report).

Each stage is its own subflow, cached and restartable on its own, so a rerun with nothing changed
finishes with no stage doing work. The catalog is parsed and every option checked before anything starts;
one Dask cluster serves every stage of a run, started only when a stage first has work. With `queue`
(the default: deployments) a second run of the same catalog on the same Prefect server waits for the first
(a Prefect concurrency limit per catalog, `flows.runtime.catalog_slot`), then takes the store's lock;
without it (the CLI) the store's lock comes first and a busy catalog is refused, naming the run that
holds it. On the loopback server a command started for itself there is no slot: the lock alone serves.
"""

from __future__ import annotations

import contextlib
import os
import time
from typing import Any

from prefect import flow, get_run_logger

from flows import observe
from flows.cluster import dask_cluster, dask_task_runner
from flows.environment import QUIET_ENV
from flows.registry import (
    by_name,
    describe,
    flow_parameters,
    load_catalog,
    load_flow,
    parse_stages,
    prepare,
    run_options,
)
from flows.runtime import catalog_slot, private_server
from pipeline.errors import ConfigError, ShapeFlowError
from pipeline.files import write_json
from pipeline.lock import StoreLock
from pipeline.stages.base import now
from pipeline.store import init_store

RUNNING: dict[str, str] = {}  # the stage this process's pipeline run is in


@flow(name="shapeflow-pipeline")
def pipeline_flow(
    catalog_name: str,
    catalog_file: str = "data_catalog.yaml",
    stages: list[str] | str | None = None,
    preset: str | None = None,
    steps: int | None = None,
    retrain: bool = False,
    dask_address: str | None = None,
    workers: int = 2,
    fail_on_error: bool = False,
    retry_failed: bool = False,
    show_progress: bool = True,
    queue: bool = True,
    world_size: int | None = None,
    gpus: int | None = None,
    prepared: dict[str, dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Run the chosen stages on one catalog. Returns {stage: summary} plus the run's timing. `prepared`: each
    stage's flow parameters as the caller resolved them from these options (the CLI, before its server
    started); None (a deployment): resolved here, before anything starts."""
    started = time.perf_counter()
    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    declared = by_name()
    chosen = [declared[name] for name in parse_stages(stages)]
    catalog = load_catalog(catalog_file, catalog_name)
    options = {
        "preset": preset,
        "steps": steps,
        "retrain": retrain,
        "fail_on_error": fail_on_error,
        "retry_failed": retry_failed,
        "world_size": world_size,
        "gpus": gpus,
    }
    given = prepared or {}
    prepared = {
        s.name: given[s.name] if s.name in given else prepare(s, catalog, run_options(s, options)) for s in chosen
    }
    summaries: dict[str, Any] = {}
    with contextlib.ExitStack() as holds:
        # A server of this command's own is no one else's: its store lock serialises the writers, and a slot
        # held there by a command killed with -9 would refuse the next one until the slot's lease expired.
        slot = contextlib.nullcontext() if private_server() else catalog_slot(catalog_name, get_run_logger(), queue)
        lock = StoreLock(catalog.store_path, owner=f"pipeline run of {catalog_name}")
        for hold in (slot, lock) if queue else (lock, slot):
            holds.enter_context(hold)
        cluster = holds.enter_context(dask_cluster(dask_address, workers))
        began = time.time()
        init_store(catalog.store_path)
        for stage in chosen:
            lock.note(stage=stage.name)  # `shapeflow status` shows where the run is
            t0 = time.perf_counter()
            run_flow = load_flow(stage)
            if stage.dask:
                run_flow = run_flow.with_options(task_runner=dask_task_runner(cluster))
            # each stage gets its prepared parameters: the run-wide options it declares, resolved (and the
            # summaries so far, if it reads them)
            params = prepared[stage.name] | ({"run": summaries} if stage.run_summary else {})
            RUNNING["stage"] = stage.name  # what a failure the command reports happened in (flows.cli)
            observe.stage_started(stage.name, catalog_name)  # lines on stderr and in the run log, as it goes
            result = run_flow(**flow_parameters(stage, catalog_name, catalog_file, show_progress, params))
            observe.stage_finished(stage.name, catalog_name, t0, describe(stage, result))
            result["stage_seconds"] = time.perf_counter() - t0
            summaries[stage.name] = result
            if fail_on_error and result.get("failed"):
                raise ShapeFlowError(f"stage {stage.name}: {len(result['failed'])} item(s) failed; see the summary")
        ended = time.time()
    run = {
        "catalog": catalog_name,
        "stages": [stage.name for stage in chosen],
        "finished": now(),
        "window": [began, ended],  # epoch seconds the run held the catalog (its slot and the store lock)
        "seconds": time.perf_counter() - started,
        "did_work": {name: bool(s.get("did_work")) for name, s in summaries.items()},
        "dask": cluster.summary(),
        "environment": {key: os.environ.get(key) for key in QUIET_ENV},
        "summaries": summaries,
    }
    write_json(catalog.layout.runs / f"{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.json", run)
    return run
