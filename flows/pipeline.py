"""The top-level Prefect flow: the registry's stages in order (preprocess -> ... -> report).

Each stage is its own subflow, cached and restartable on its own, so a rerun with nothing changed
finishes with no stage doing work. The catalog is parsed and every option checked before the cluster
starts; one Dask cluster serves every stage of a run, and the catalog's store is locked for the whole run:
a second run on the same catalog is refused with a clear message.
"""

from __future__ import annotations

import inspect
import time
from typing import Any

from prefect import flow

from flows.registry import BY_NAME, check, load_catalog, parse_stages
from flows.runtime import dask_cluster, dask_task_runner
from pipeline.errors import ShapeFlowError
from pipeline.files import write_json
from pipeline.stages.base import now
from pipeline.store import StoreLock, init_store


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
) -> dict[str, Any]:
    """Run the chosen stages on one catalog. Returns {stage: summary} plus the run's timing."""
    started = time.perf_counter()
    chosen = [BY_NAME[name] for name in parse_stages(stages)]
    catalog = load_catalog(catalog_file, catalog_name)
    options = {"preset": preset, "steps": steps, "retrain": retrain, "fail_on_error": fail_on_error,
               "retry_failed": retry_failed, "show_progress": show_progress}  # fmt: skip
    for stage in chosen:
        check(stage, catalog, options)
    summaries: dict[str, Any] = {}
    init_store(catalog.store_path)
    with (
        StoreLock(catalog.store_path, owner=f"pipeline run of {catalog_name}"),
        dask_cluster(dask_address, workers) as address,
    ):
        for stage in chosen:
            t0 = time.perf_counter()
            run_flow = stage.load_flow()
            if stage.dask:
                run_flow = run_flow.with_options(task_runner=dask_task_runner(address))
            accepted = inspect.signature(run_flow.fn).parameters
            params = {k: v for k, v in {**options, "run": summaries}.items() if k in accepted}
            result = run_flow(catalog_name=catalog_name, catalog_file=catalog_file, **params)
            result["stage_seconds"] = time.perf_counter() - t0
            summaries[stage.name] = result
            if fail_on_error and result.get("failed"):
                raise ShapeFlowError(f"stage {stage.name}: {len(result['failed'])} item(s) failed; see the summary")
    run = {
        "catalog": catalog_name,
        "stages": [stage.name for stage in chosen],
        "finished": now(),
        "seconds": time.perf_counter() - started,
        "did_work": {name: bool(s.get("did_work")) for name, s in summaries.items()},
        "summaries": summaries,
    }
    write_json(catalog.layout.runs / f"{time.strftime('%Y%m%d-%H%M%S')}.json", run)
    return run
